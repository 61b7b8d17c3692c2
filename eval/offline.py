"""Offline metrics: action error (paper Table II), Stage-1 error against persistence, success statistics.

The cores of `psr eval actions`, `psr eval stage1` and `psr reproduce`'s tables; every function is a pure
composition of metric sums, so the commands stay thin and any method (`psr_jax.methods`) is evaluated
by the same code.

Action error (Table II protocol). Normalized action space; an element counts iff its dimension is in the
action mask and its step is inside the episode (`action_pad_mask`). Errors are *summed* over batches
and divided once at the end, so a batch with fewer valid elements does not weigh more:

    MSE = sum_valid (a_hat - a)^2 / n_valid          L1 = sum_valid |a_hat - a| / n_valid

The flow noise of batch i is drawn from fold_in(key(seed), i), so two runs of the same policy agree.
References on the same elements: the all-zero normalized action (`zero_action`) and any the caller names
(`references`, e.g. `psr eval actions`' `hold_state`: the absolute target = the current joint state, i.e.
delta 0), each a chunk in the same normalized space.

Stage 1. Per target (F/T, effort, displacement) the masked MSE in the normalized space with the training
masks (`psr_jax.losses.prediction_sse`: displacement over the action mask only) next to the persistence
baseline (`psr_jax.losses.persistence_baseline`) on the same windows, and

    relative_reduction = 1 - MSE_model / MSE_persistence       (> 0: better than persistence)

Success rates: 95% Wilson score intervals (`psr_eval.sim.evaluate.wilson_interval`).

No einsums; shape letters: B batch, k action horizon, A action dims, p prediction horizon, C channels.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np
from psr_eval.sim.evaluate import wilson_interval

TARGETS: tuple[str, str, str] = ("ft", "effort", "displacement")  # = psr_jax.losses.TARGETS


@dataclasses.dataclass(frozen=True)
class ErrorSums:
    """Sum of squared errors, sum of absolute errors and element count over the valid entries."""

    se: float = 0.0
    ae: float = 0.0
    count: float = 0.0

    def __add__(self, other: ErrorSums) -> ErrorSums:
        return ErrorSums(self.se + other.se, self.ae + other.ae, self.count + other.count)

    @property
    def mse(self) -> float:
        return self.se / self.count if self.count > 0 else math.nan

    @property
    def l1(self) -> float:
        return self.ae / self.count if self.count > 0 else math.nan

    def to_json(self) -> dict[str, float]:
        return {"mse": self.mse, "l1": self.l1, "count": self.count}


def _check(name: str, x: np.ndarray, shape: tuple[int, ...]) -> None:
    if x.shape != shape:
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(x.shape)}")


def action_error_sums(pred: Any, actions: Any, action_mask: Any, action_pad_mask: Any) -> ErrorSums:
    """Error sums of predicted action chunks pred [B, k, A] against `actions` [B, k, A] over the action-mask
    dims (`action_mask` [B, A] or [A]) and the steps inside the episode (`action_pad_mask` [B, k])."""
    pred, target = np.asarray(pred, np.float64), np.asarray(actions, np.float64)
    if pred.ndim != 3:
        raise ValueError(f"pred: expected shape [B, k, A], got {list(pred.shape)}")
    b, k, a = pred.shape
    _check("actions", target, (b, k, a))
    dims = np.broadcast_to(np.asarray(action_mask, bool), (b, a)) if np.ndim(action_mask) == 1 else np.asarray(action_mask, bool)
    _check("action_mask", dims, (b, a))
    steps = np.asarray(action_pad_mask, bool)
    _check("action_pad_mask", steps, (b, k))
    mask = dims[:, None, :] & steps[:, :, None]
    err = np.where(mask, pred - target, 0.0)  # invalid entries contribute exactly 0 (even NaN padding)
    return ErrorSums(float(np.sum(err**2)), float(np.sum(np.abs(err))), float(np.sum(mask)))


def batch_action_error_sums(pred: Any, batch: Mapping[str, Any]) -> ErrorSums:
    """`action_error_sums` with the target and masks of a loader batch (schema keys)."""
    return action_error_sums(pred, batch["actions"], batch["action_mask"], batch["action_pad_mask"])


def _model_inputs(batch: Mapping[str, Any]):
    from psr_train.policy import model_inputs  # the one batch -> (Observation, SensorHistory) conversion

    return model_inputs(batch)


def evaluate_actions(
    model: Any,
    params: Any,
    batches: Iterable[Mapping[str, Any]],
    *,
    seed: int = 0,
    num_steps: int = 10,
    inputs: Callable[[Mapping[str, Any]], tuple[Any, Any]] = _model_inputs,
    progress: Callable[[int], None] | None = None,
    to_raw: Callable[[np.ndarray, Mapping[str, Any]], np.ndarray] | None = None,
    references: Mapping[str, Callable[[Mapping[str, Any]], np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Held-out action MSE / L1 of `model.sample_actions` (any method) and of reference chunks.

    {"model": {"mse", "l1", "count"}, "zero_action": {...}, <reference>: {...}, "batches": n, "seed": seed,
    "num_steps": ...}; `references` maps a name to `batch -> normalized chunk [B, k, A]`. With `to_raw`
    (`(normalized [B, k, A], batch) -> the robot's units [B, k, J]`, absolute targets: a delta-action
    policy adds the batch's joint state back) also "raw": {"rmse": [J] per channel, "count": steps per
    channel} over the same steps (`raw_channel_se`), and each reference gets its own "raw". One jitted
    program serves every batch of the same shape.
    """
    import jax

    sample = jax.jit(lambda p, rng, obs, sensors: model.sample_actions(p, rng, obs, sensors, num_steps=num_steps))
    key = jax.random.key(seed)
    refs = {"zero_action": lambda b, pred: np.zeros_like(pred)}
    refs |= {name: (lambda b, pred, f=f: np.asarray(f(b), np.float64)) for name, f in (references or {}).items()}
    sums = {name: ErrorSums() for name in ("model", *refs)}
    raw_se: dict[str, Any] = {name: None for name in sums}
    raw_count, n = 0.0, 0
    for i, batch in enumerate(batches):
        obs, sensors = inputs(batch)
        pred = np.asarray(jax.device_get(sample(params, jax.random.fold_in(key, i), obs, sensors)))
        chunks = {"model": pred} | {name: ref(batch, pred) for name, ref in refs.items()}
        target_raw = None if to_raw is None else to_raw(np.asarray(batch["actions"]), batch)
        for name, chunk in chunks.items():
            sums[name] = sums[name] + batch_action_error_sums(chunk, batch)
            if to_raw is not None:
                se, count = raw_channel_se(to_raw(chunk, batch), target_raw, batch["action_pad_mask"])
                raw_se[name] = se if raw_se[name] is None else raw_se[name] + se
        if to_raw is not None:
            raw_count += count
        n += 1
        if progress is not None:
            progress(n)
    out = {name: e.to_json() for name, e in sums.items()} | {"batches": n, "seed": seed, "num_steps": num_steps}
    if to_raw is not None and n:
        raw = {name: {"rmse": np.sqrt(se / max(raw_count, 1.0)).tolist(), "count": raw_count} for name, se in raw_se.items()}
        out["raw"] = raw["model"]
        for name in refs:
            out[name]["raw"] = raw[name]
    return out


def raw_channel_se(pred: Any, target: Any, action_pad_mask: Any) -> tuple[np.ndarray, float]:
    """Per-channel sum of squared errors of raw (unnormalized) chunks pred, target [B, k, J] over the steps
    inside the episode (`action_pad_mask` [B, k]), and that step count (the same for every channel)."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.ndim != 3:
        raise ValueError(f"pred: expected shape [B, k, J], got {list(pred.shape)}")
    _check("target", target, pred.shape)
    steps = np.asarray(action_pad_mask, bool)
    _check("action_pad_mask", steps, pred.shape[:2])
    err = np.where(steps[:, :, None], pred - target, 0.0)
    return np.sum(err**2, axis=(0, 1)), float(np.sum(steps))


# -------------------------------------------------------------------------------------------------
# Stage 1


@dataclasses.dataclass(frozen=True)
class Stage1Sums:
    """Per target: model SSE, persistence SSE and the (shared) valid count, summed over batches."""

    sums: Mapping[str, tuple[float, float, float]] = dataclasses.field(
        default_factory=lambda: {t: (0.0, 0.0, 0.0) for t in TARGETS}
    )

    def __add__(self, other: Stage1Sums) -> Stage1Sums:
        return Stage1Sums({t: tuple(a + b for a, b in zip(self.sums[t], other.sums[t], strict=True)) for t in TARGETS})

    def table(self) -> dict[str, dict[str, float]]:
        """{target: {"mse", "persistence_mse", "relative_reduction", "count"}}."""
        out = {}
        for t in TARGETS:
            sse_m, sse_p, n = self.sums[t]
            mse = sse_m / n if n > 0 else math.nan
            base = sse_p / n if n > 0 else math.nan
            reduction = 1.0 - mse / base if n > 0 and base > 0 else math.nan
            out[t] = {"mse": mse, "persistence_mse": base, "relative_reduction": reduction, "count": n}
        return out


def stage1_error_sums(pred: Any, targets: Mapping[str, Any], history: Mapping[str, Any]) -> Stage1Sums:
    """Sums of one batch: `pred` a `psr_jax.decoder.Predictions`, `targets` the five target keys,
    `history` the batch's ft_history / joint_effort_history / history_mask (for persistence). Persistence's
    zero displacement is `targets["displacement_zero"]`, normalize(0) in the displacement's own stats."""
    from psr_jax.losses import persistence_baseline, prediction_sse

    p = np.shape(pred.future_ft)[1]
    base = persistence_baseline(history["ft_history"], history["joint_effort_history"], history["history_mask"], p,
                                targets["displacement_zero"])
    ours, persist = prediction_sse(pred, targets), prediction_sse(base, targets)
    return Stage1Sums({t: (float(ours[t][0]), float(persist[t][0]), float(ours[t][1])) for t in TARGETS})


def stage1_predictions(model: Any, params: Any, obs: Any, sensors: Any) -> Any:
    """The prediction decoder's output of a PSR-VLA model (the same path as its `stage1_loss`)."""
    from openpi_bridge.observation import preprocess_observation
    from psr_jax.psr_vla import validate_inputs

    validate_inputs(model.config, obs, sensors)
    obs = preprocess_observation(obs, model.config.pi05)
    tokens, masks = model.pi05.embed_images(params, obs)
    encoded = model.encode(params, tokens, masks, sensors)
    return model.predict(params, encoded, sensors)  # residual heads: changes from the last observed frame


def evaluate_stage1(
    model: Any,
    params: Any,
    batches: Iterable[Mapping[str, Any]],
    *,
    inputs: Callable[[Mapping[str, Any]], tuple[Any, Any]] = _model_inputs,
    keep: int = 0,
) -> tuple[dict[str, dict[str, float]], list[tuple[Mapping[str, Any], Any]]]:
    """(Stage-1 table over `batches`, the first `keep` (batch, Predictions) pairs for plotting)."""
    import jax
    from psr_train.policy import training_targets

    predict = jax.jit(lambda p, obs, sensors: stage1_predictions(model, p, obs, sensors))
    total, kept = Stage1Sums(), []
    for batch in batches:
        obs, sensors = inputs(batch)
        pred = jax.device_get(predict(params, obs, sensors))
        # The targets as training scores them: with the task's per-channel masks (ft_mask, effort_mask: an
        # idle arm's channels are not forecast), or the error would count channels the model never learnt.
        total = total + stage1_error_sums(pred, training_targets(batch), batch)
        if len(kept) < keep:
            kept.append((batch, pred))
    return total.table(), kept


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
