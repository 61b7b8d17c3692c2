"""Held-out evaluation of both stages (the `eval/` rows of metrics.jsonl and the demo's table).

Stage 1: MSE per target (F/T, effort, displacement) in the normalized space, next to the persistence
baseline (paper Sec. V: last observed frame repeated, zero displacement) on the same windows and masks.
Stage 2: action MSE / L1 of `sample_actions` over the action-mask dims and the steps inside the episode
(paper Table II's metric, normalized space), next to the all-zero action.

Errors are summed over batches and divided at the end (`psr_jax.losses.prediction_sse`), so batches with
fewer valid elements do not weigh more. Each batch's flow noise is fold_in(key, batch index): the same
noise before and after training.

No einsums; shape letters: B batch, k action horizon, A action dims.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp

from psr_jax.losses import TARGETS, persistence_baseline, prediction_sse


def make_stage1_eval(model: Any) -> Callable:
    """`(params, batch) -> {target: (sse_model, sse_persistence, count)}` (pure; jit it with shardings)."""
    from psr_train.policy import model_inputs, training_targets

    c = model.config.psr

    def evaluate(params, batch):
        obs, sensors = model_inputs(batch)
        targets = training_targets(batch)
        _, metrics = model.stage1_loss(params, obs, sensors, targets)
        base = persistence_baseline(batch["ft_history"], batch["joint_effort_history"], batch["history_mask"],
                                    c.horizon, batch["displacement_zero"])
        # Same masks for both: the baseline's count is the model's, and the model's SSE is MSE x count.
        return {k: (metrics[f"mse/{k}"] * n, sse, n) for k, (sse, n) in prediction_sse(base, targets).items()}

    return evaluate


def action_errors(pred: jax.Array, batch: Mapping[str, Any]) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(sum of squared errors, sum of absolute errors, count) over the action-mask dims of the steps
    inside the episode: pred, batch["actions"] float[B, k, A], action_mask bool[B, A], action_pad_mask bool[B, k]."""
    target = jnp.asarray(batch["actions"], jnp.float32)
    mask = jnp.asarray(batch["action_mask"])[:, None, :] & jnp.asarray(batch["action_pad_mask"])[:, :, None]
    err = jnp.where(mask, jnp.asarray(pred, jnp.float32) - target, 0.0)
    return jnp.sum(err**2), jnp.sum(jnp.abs(err)), jnp.sum(mask.astype(jnp.float32))


def make_stage2_eval(model: Any, num_steps: int) -> Callable:
    """`(params, rng, batch) -> {"model": (se, ae, count), "zero_action": (se, ae, count)}` (pure)."""
    from psr_train.policy import model_inputs

    def evaluate(params, rng, batch):
        obs, sensors = model_inputs(batch)
        pred = model.sample_actions(params, rng, obs, sensors, num_steps=num_steps)
        return {"model": action_errors(pred, batch), "zero_action": action_errors(jnp.zeros_like(pred), batch)}

    return evaluate


def stage1_heldout(eval_fn: Callable, params: Any, batches: Iterable[Mapping[str, Any]]) -> dict[str, float | None]:
    """{"eval/<target>/mse", "eval/<target>/persistence_mse", "eval/<target>/ratio", "eval/<target>/count"}.

    A target with no unmasked value (a dataset without efforts: the whole stream masked) has count 0 and
    None (JSON null) for the rest: no number to report, and no NaN in metrics.jsonl. `ratio` is None too
    when the persistence baseline is exact (SSE 0).
    """
    acc: dict[str, list[float]] = {k: [0.0, 0.0, 0.0] for k in TARGETS}
    for batch in batches:
        for k, vals in jax.device_get(eval_fn(params, batch)).items():
            acc[k] = [a + float(v) for a, v in zip(acc[k], vals, strict=True)]
    out: dict[str, float | None] = {}
    for k, (sse_m, sse_p, n) in acc.items():
        out[f"eval/{k}/mse"] = sse_m / n if n > 0 else None
        out[f"eval/{k}/persistence_mse"] = sse_p / n if n > 0 else None
        out[f"eval/{k}/ratio"] = sse_m / sse_p if n > 0 and sse_p > 0 else None
        out[f"eval/{k}/count"] = n
    return out


def stage2_heldout(eval_fn: Callable, params: Any, batches: Iterable[Mapping[str, Any]], rng: jax.Array
                   ) -> dict[str, float | None]:
    """{"eval/action_mse", "eval/action_l1", "eval/zero_action_mse", "eval/zero_action_l1", "eval/count"}
    (count 0: the errors are None, as in `stage1_heldout`)."""
    acc = {"model": [0.0, 0.0, 0.0], "zero_action": [0.0, 0.0, 0.0]}
    for i, batch in enumerate(batches):
        for k, vals in jax.device_get(eval_fn(params, jax.random.fold_in(rng, i), batch)).items():
            acc[k] = [a + float(v) for a, v in zip(acc[k], vals, strict=True)]
    out: dict[str, float | None] = {}
    for name, prefix in (("model", "eval/action"), ("zero_action", "eval/zero_action")):
        se, ae, n = acc[name]
        out[f"{prefix}_mse"], out[f"{prefix}_l1"] = (se / n, ae / n) if n > 0 else (None, None)
    out["eval/count"] = acc["model"][2]
    return out
