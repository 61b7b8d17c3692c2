"""Offline metrics: the drivers of `psr eval actions` / `psr eval stage1` and `psr reproduce`'s success tables.

The metrics themselves are `psr_jax.heldout`'s (the functions training's `eval/` rows use: same numbers on
the same windows and key); this module runs them over every window of a dataset, so any method
(`psr_jax.methods`) is evaluated by the same code:

- `evaluate_actions`: action MSE / L1 (paper Table II protocol, normalized space) of the model and of the
  all-zero action, plus any reference chunks the caller names (`references`, e.g. `psr eval actions`'
  `hold_state`: the absolute target = the current joint state, i.e. delta 0), all on the same elements,
  and optionally the errors in the robot's units (`to_raw`).
- `evaluate_stage1`: per target (F/T, effort, displacement) the masked MSE next to the persistence
  baseline, relative_reduction = 1 - MSE_model / MSE_persistence (> 0: better than persistence).
- `reference_stage1_sums` / `with_reference`: a reference forecaster (`psr_eval.ridge`'s linear map) scored
  by the same masked sums on the same windows, added to that table as `<name>_mse` and
  `<name>_relative_reduction` (same convention: 1 - MSE_<name> / MSE_persistence).

Success rates: 95% Wilson score intervals (`psr_eval.sim.evaluate.wilson_interval`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from psr_eval.sim.evaluate import wilson_interval

from psr_jax import heldout
from psr_jax.decoder import Predictions
from psr_jax.losses import TARGETS, prediction_sse
from psr_jax.model_inputs import model_inputs, training_targets


# The jitted programs, memoized per (model, ...): the models are frozen dataclasses, equal when their configs
# are, so evaluating several parameter sets of one model in a process (`psr reproduce` runs every step in
# this one process: one method's `psr eval actions` on every task, one config) traces and compiles once,
# not once per call.
@functools.lru_cache(maxsize=32)
def _stage2_program(model: Any, num_steps: int, inputs: Callable) -> Callable:
    import jax

    return jax.jit(functools.partial(heldout.stage2_batch, model, num_steps=num_steps, inputs=inputs))


@functools.lru_cache(maxsize=32)
def _stage1_program(model: Any, inputs: Callable, predict: Callable) -> Callable:
    import jax

    return jax.jit(functools.partial(heldout.stage1_batch, model, inputs=inputs, predict=predict))


def evaluate_actions(
    model: Any,
    params: Any,
    batches: Iterable[Mapping[str, Any]],
    *,
    seed: int = 0,
    num_steps: int = 10,
    inputs: Callable[[Mapping[str, Any]], tuple[Any, Any]] = model_inputs,
    progress: Callable[[int], None] | None = None,
    to_raw: Callable[[np.ndarray, Mapping[str, Any]], np.ndarray] | None = None,
    references: Mapping[str, Callable[[Mapping[str, Any]], np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Held-out action MSE / L1 of `model.sample_actions` (any method) and of reference chunks.

    {"model": {"mse", "l1", "count"}, "zero_action": {...}, <reference>: {...}, "batches": n, "seed": seed,
    "num_steps": ...}; `references` maps a name to `batch -> normalized chunk [B, k, A]`. With `to_raw`
    (`(normalized [B, k, A], batch) -> the robot's units [B, k, J]`, absolute targets: a delta-action
    policy adds the batch's joint state back) also "raw": {"rmse": [J] per channel, "count": steps per
    channel} over the same steps (`heldout.raw_channel_se`), and each reference gets its own "raw". One
    jitted program (`heldout.stage2_batch`, flow noise fold_in(key(seed), i)) serves every batch of the
    same shape.
    """
    import jax

    evaluate = _stage2_program(model, num_steps, inputs)
    references = dict(references or {})
    sums = {name: heldout.ErrorSums() for name in ("model", "zero_action", *references)}
    raw_se: dict[str, Any] = {name: 0.0 for name in sums}
    raw_count, n = 0.0, 0
    for key, batch in heldout.batch_keys(jax.random.key(seed), batches):
        batch_sums, pred = jax.device_get(evaluate(params, key, batch))
        chunks = {"model": np.asarray(pred), "zero_action": np.zeros_like(pred)}
        chunks |= {name: np.asarray(f(batch), np.float64) for name, f in references.items()}
        batch_sums |= {name: heldout.action_errors(chunks[name], batch) for name in references}
        for name, s in heldout.fetch(batch_sums).items():
            sums[name] += s
        if to_raw is not None:
            target_raw = to_raw(np.asarray(batch["actions"]), batch)
            for name, chunk in chunks.items():
                se, count = heldout.raw_channel_se(to_raw(chunk, batch), target_raw, batch["action_pad_mask"])
                raw_se[name] = raw_se[name] + se
            raw_count += count
        n += 1
        if progress is not None:
            progress(n)
    out = {name: e.to_json() for name, e in sums.items()} | {"batches": n, "seed": seed, "num_steps": num_steps}
    if to_raw is not None and n:
        raw = {name: {"rmse": np.sqrt(se / max(raw_count, 1.0)).tolist(), "count": raw_count} for name, se in raw_se.items()}
        out["raw"] = raw["model"]
        for name in sums.keys() - {"model"}:
            out[name]["raw"] = raw[name]
    return out


def evaluate_stage1(
    model: Any,
    params: Any,
    batches: Iterable[Mapping[str, Any]],
    *,
    inputs: Callable[[Mapping[str, Any]], tuple[Any, Any]] = model_inputs,
    keep: int = 0,
) -> tuple[dict[str, dict[str, float]], list[tuple[Mapping[str, Any], Any]]]:
    """(Stage-1 table over `batches`, the first `keep` (batch, Predictions) pairs for plotting), by one
    jitted program (`heldout.stage1_batch`)."""
    import jax

    evaluate = _stage1_program(model, inputs, heldout.stage1_predictions)
    total, kept = heldout.Stage1Sums(), []
    for batch in batches:
        batch_sums, pred = jax.device_get(evaluate(params, batch))
        total += heldout.fetch(batch_sums)
        if len(kept) < keep:
            kept.append((batch, pred))
    return total.table(), kept


def reference_stage1_sums(predict: Callable[[Mapping[str, Any]], tuple[Any, Any, Any]],
                          batches: Iterable[Mapping[str, Any]]) -> dict[str, tuple[float, float]]:
    """{target: (SSE, count)} of a reference forecaster over `batches` (`predict(batch)` -> (future_ft
    [B, p, C_ft], future_effort [B, p, C_eff], displacement [B, A]) in the normalized space), with the
    training masks of `heldout.stage1_batch` (`psr_jax.losses.prediction_sse` of `training_targets`)."""
    out = {t: (0.0, 0.0) for t in TARGETS}
    for batch in batches:
        sums = heldout.fetch(prediction_sse(Predictions(*predict(batch)), training_targets(batch)))
        out = {t: (out[t][0] + sums[t][0], out[t][1] + sums[t][1]) for t in TARGETS}
    return out


def with_reference(table: Mapping[str, Mapping[str, float]], name: str,
                   sums: Mapping[str, tuple[float, float]]) -> dict[str, dict[str, float]]:
    """`table` (`evaluate_stage1`'s) with `<name>_mse` and `<name>_relative_reduction` per target. The
    reference must have been scored on the same elements (its counts equal the table's), or it is an error."""
    out = {}
    for t, row in table.items():
        sse, n = sums[t]
        if n != row["count"]:
            raise ValueError(f"reference {name!r}, target {t}: scored {n:.0f} elements, the table {row['count']:.0f}")
        mse = sse / n if n > 0 else math.nan
        base = row["persistence_mse"]
        reduction = 1.0 - mse / base if n > 0 and base > 0 else math.nan
        out[t] = {**row, f"{name}_mse": mse, f"{name}_relative_reduction": reduction}
    return out


# -------------------------------------------------------------------------------------------------
# Success statistics (Table I)


def success_cell(successes: int, trials: int) -> dict[str, Any]:
    lo, hi = wilson_interval(successes, trials)
    return {"successes": successes, "trials": trials, "success_rate": successes / trials, "wilson95": [lo, hi]}


def success_table(counts: Mapping[str, Mapping[str, tuple[int, int]]]) -> dict[str, dict[str, Any]]:
    """{method: {task: (successes, trials)}} -> {method: {task: cell, "overall": cell}} (cell: successes,
    trials, success_rate, wilson95 = [lo, hi]); "overall" pools every trial of the method."""
    out: dict[str, dict[str, Any]] = {}
    for method, per_task in counts.items():
        row = {task: success_cell(int(s), int(n)) for task, (s, n) in per_task.items()}
        total_s = sum(int(s) for s, _ in per_task.values())
        total_n = sum(int(n) for _, n in per_task.values())
        row["overall"] = success_cell(total_s, total_n)
        out[method] = row
    return out


def intervals_overlap(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether two cells' Wilson intervals overlap (non-overlap: the comparison separates)."""
    (alo, ahi), (blo, bhi) = a["wilson95"], b["wilson95"]
    return not (ahi < blo or bhi < alo)
