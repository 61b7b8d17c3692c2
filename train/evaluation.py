"""Training's held-out evaluation: the `eval/` rows of metrics.jsonl (and the demo's table).

The metrics are `psr_jax.heldout`'s, the same functions `psr eval` reports with: Stage 1, MSE per target
(F/T, effort, displacement) in the normalized space next to the persistence baseline on the same windows
and masks; Stage 2, action MSE / L1 of `sample_actions` over the action-mask dims and the steps inside the
episode (paper Table II's metric), next to the all-zero action. What is training's own: the per-batch
programs return only the sums (the loop jits them with the run's shardings), and the rows' names
(`eval/...`, None where nothing counts).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax

from psr_jax import heldout


def make_stage1_eval(model: Any) -> Callable:
    """`(params, batch) -> {target: (sse_model, sse_persistence, count)}` (pure; jit it with shardings)."""
    return lambda params, batch: heldout.stage1_batch(model, params, batch)[0].sums


def make_stage2_eval(model: Any, num_steps: int) -> Callable:
    """`(params, rng, batch) -> {"model": (se, ae, count), "zero_action": (se, ae, count)}` (pure)."""
    return lambda params, rng, batch: heldout.stage2_batch(model, params, rng, batch, num_steps=num_steps)[0]


def stage1_heldout(eval_fn: Callable, params: Any, batches: Iterable[Mapping[str, Any]]) -> dict[str, float | None]:
    """{"eval/<target>/mse", "eval/<target>/persistence_mse", "eval/<target>/ratio", "eval/<target>/count"}.

    A target with no unmasked value (a dataset without efforts: the whole stream masked) has count 0 and
    None (JSON null) for the rest: no number to report, and no NaN in metrics.jsonl. `ratio` is None too
    when the persistence baseline is exact (SSE 0).
    """
    total = heldout.Stage1Sums()
    for batch in batches:
        sums = heldout.fetch(eval_fn(params, batch))
        total += heldout.Stage1Sums({t: heldout.TargetSums(*s) for t, s in sums.items()})
    out: dict[str, float | None] = {}
    for k, (sse_m, sse_p, n) in total.sums.items():
        out[f"eval/{k}/mse"] = sse_m / n if n > 0 else None
        out[f"eval/{k}/persistence_mse"] = sse_p / n if n > 0 else None
        out[f"eval/{k}/ratio"] = sse_m / sse_p if n > 0 and sse_p > 0 else None
        out[f"eval/{k}/count"] = n
    return out


def stage2_heldout(eval_fn: Callable, params: Any, batches: Iterable[Mapping[str, Any]], rng: jax.Array
                   ) -> dict[str, float | None]:
    """{"eval/action_mse", "eval/action_l1", "eval/zero_action_mse", "eval/zero_action_l1", "eval/count"}
    (count 0: the errors are None, as in `stage1_heldout`)."""
    total = {"model": heldout.ErrorSums(), "zero_action": heldout.ErrorSums()}
    for key, batch in heldout.batch_keys(rng, batches):
        for name, sums in heldout.fetch(eval_fn(params, key, batch)).items():
            total[name] += sums
    out: dict[str, float | None] = {}
    for name, prefix in (("model", "eval/action"), ("zero_action", "eval/zero_action")):
        e = total[name]
        out[f"{prefix}_mse"], out[f"{prefix}_l1"] = (e.mse, e.l1) if e.count > 0 else (None, None)
    out["eval/count"] = total["model"].count
    return out
