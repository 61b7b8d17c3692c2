"""Held-out metrics of both stages: the one definition behind training's `eval/` rows and `psr eval`.

Two drivers read these functions: `psr_train.evaluation` (a few held-out batches inside the training
loop, jitted with the run's shardings) and `psr_eval.offline` (every window of a dataset, `psr eval
stage1|actions`); given the same batches and key they report the same numbers.

Per batch (pure, jit-able; sums in float32 on the device):

    stage1_batch(model, params, batch)            -> (Stage1Sums, Predictions)
    stage2_batch(model, params, rng, batch, ...)  -> ({"model", "zero_action"}: ErrorSums, chunk [B, k, A])

Across batches the sums are fetched (`fetch`, Python floats) and added on the host, then divided once, so
a batch with fewer valid elements does not weigh more:

    MSE = sum_valid (a_hat - a)^2 / n_valid          L1 = sum_valid |a_hat - a| / n_valid

Stage 1 (Eq. (1)'s targets in the normalized space, with the training masks: `psr_jax.losses.prediction_sse`,
the task's F/T and effort channel masks, displacement over the action mask only) sits next to the
persistence baseline (paper Sec. V: last observed frame repeated, zero displacement, i.e. the normalized
zero `displacement_zero`) on the same windows and masks. Stage 2 (paper Table II): an element counts iff
its dimension is in the action mask and its step is inside the episode (`action_pad_mask`); the all-zero
normalized action (`zero_action`) is scored on the same elements.

Flow noise: batch i draws from fold_in(key, i) (`batch_keys`), so the same windows get the same noise in
every run, before and after training.

No einsums; shape letters: B batch, k action horizon, A action dims, J robot joints, p prediction horizon.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from openpi_bridge.observation import preprocess_observation
from psr_jax.losses import TARGETS, persistence_baseline, prediction_sse
from psr_jax.model_inputs import model_inputs, training_targets
from psr_jax.psr_vla import validate_inputs

Inputs = Callable[[Mapping[str, Any]], tuple[Any, Any]]


class ErrorSums(NamedTuple):
    """Sum of squared errors, sum of absolute errors and element count over the valid entries."""

    se: Any = 0.0
    ae: Any = 0.0
    count: Any = 0.0

    def __add__(self, other: tuple) -> ErrorSums:  # elementwise (not tuple concatenation)
        return ErrorSums(*(a + b for a, b in zip(self, other, strict=True)))

    @property
    def mse(self) -> float:
        return float(self.se) / float(self.count) if self.count > 0 else math.nan

    @property
    def l1(self) -> float:
        return float(self.ae) / float(self.count) if self.count > 0 else math.nan

    def to_json(self) -> dict[str, float]:
        return {"mse": self.mse, "l1": self.l1, "count": float(self.count)}


class TargetSums(NamedTuple):
    """One Stage-1 target: the model's SSE, the persistence baseline's SSE, and the valid count they share."""

    model: Any = 0.0
    persistence: Any = 0.0
    count: Any = 0.0

    def __add__(self, other: tuple) -> TargetSums:
        return TargetSums(*(a + b for a, b in zip(self, other, strict=True)))


@struct.dataclass
class Stage1Sums:
    """Per target (`TARGETS`): `TargetSums`, summed over batches."""

    sums: Mapping[str, TargetSums] = struct.field(default_factory=lambda: {t: TargetSums() for t in TARGETS})

    def __add__(self, other: Stage1Sums) -> Stage1Sums:
        return Stage1Sums({t: self.sums[t] + other.sums[t] for t in TARGETS})

    def table(self) -> dict[str, dict[str, float]]:
        """{target: {"mse", "persistence_mse", "relative_reduction", "count"}} (NaN where nothing counts);
        relative_reduction = 1 - MSE_model / MSE_persistence (> 0: better than persistence)."""
        out = {}
        for t in TARGETS:
            sse_m, sse_p, n = (float(x) for x in self.sums[t])
            mse = sse_m / n if n > 0 else math.nan
            base = sse_p / n if n > 0 else math.nan
            reduction = 1.0 - mse / base if n > 0 and base > 0 else math.nan
            out[t] = {"mse": mse, "persistence_mse": base, "relative_reduction": reduction, "count": n}
        return out


def fetch(sums: Any) -> Any:
    """A batch's sums (any pytree of scalars) as Python floats: from here on they add up in float64."""
    return jax.tree.map(float, jax.device_get(sums))


def batch_keys(key: jax.Array, batches: Iterable[Mapping[str, Any]]) -> Iterator[tuple[jax.Array, Mapping[str, Any]]]:
    """(flow-noise key, batch) pairs: batch i draws from fold_in(key, i)."""
    for i, batch in enumerate(batches):
        yield jax.random.fold_in(key, i), batch


# -------------------------------------------------------------------------------------------------
# Stage 2: actions


def _check(name: str, x: Any, shape: tuple[int, ...]) -> None:
    if tuple(np.shape(x)) != tuple(shape):
        raise ValueError(f"{name}: expected shape {list(shape)}, got {list(np.shape(x))}")


def action_error_sums(pred: Any, actions: Any, action_mask: Any, action_pad_mask: Any) -> ErrorSums:
    """Error sums of predicted action chunks pred [B, k, A] against `actions` [B, k, A] over the action-mask
    dims (`action_mask` [B, A] or [A]) and the steps inside the episode (`action_pad_mask` [B, k])."""
    if np.ndim(pred) != 3:
        raise ValueError(f"pred: expected shape [B, k, A], got {list(np.shape(pred))}")
    b, k, a = np.shape(pred)
    _check("actions", actions, (b, k, a))
    dims = jnp.asarray(action_mask)
    if dims.ndim == 1:
        dims = jnp.broadcast_to(dims, (b, a))
    _check("action_mask", dims, (b, a))
    _check("action_pad_mask", action_pad_mask, (b, k))
    mask = dims[:, None, :] & jnp.asarray(action_pad_mask)[:, :, None]
    # Invalid entries contribute exactly 0 (even NaN padding).
    err = jnp.where(mask, jnp.asarray(pred, jnp.float32) - jnp.asarray(actions, jnp.float32), 0.0)
    return ErrorSums(jnp.sum(err**2), jnp.sum(jnp.abs(err)), jnp.sum(mask.astype(jnp.float32)))


def action_errors(pred: Any, batch: Mapping[str, Any]) -> ErrorSums:
    """`action_error_sums` with the target and masks of a loader batch (schema keys)."""
    return action_error_sums(pred, batch["actions"], batch["action_mask"], batch["action_pad_mask"])


def raw_channel_se(pred: Any, target: Any, action_pad_mask: Any) -> tuple[np.ndarray, float]:
    """Per-channel sum of squared errors of raw (unnormalized) chunks pred, target [B, k, J] over the steps
    inside the episode (`action_pad_mask` [B, k]), and that step count (the same for every channel).
    On the host in float64: the robot's units come from host-side unnormalization."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if pred.ndim != 3:
        raise ValueError(f"pred: expected shape [B, k, J], got {list(pred.shape)}")
    _check("target", target, pred.shape)
    steps = np.asarray(action_pad_mask, bool)
    _check("action_pad_mask", steps, pred.shape[:2])
    err = np.where(steps[:, :, None], pred - target, 0.0)
    return np.sum(err**2, axis=(0, 1)), float(np.sum(steps))


def stage2_batch(model: Any, params: Any, rng: jax.Array, batch: Mapping[str, Any], *, num_steps: int,
                 inputs: Inputs = model_inputs) -> tuple[dict[str, ErrorSums], jax.Array]:
    """({"model": ErrorSums, "zero_action": ErrorSums}, the sampled chunk [B, k, A]) of one batch: any
    method's `sample_actions` with `num_steps` Euler steps and flow noise from `rng`."""
    obs, sensors = inputs(batch)
    pred = model.sample_actions(params, rng, obs, sensors, num_steps=num_steps)
    return {"model": action_errors(pred, batch), "zero_action": action_errors(jnp.zeros_like(pred), batch)}, pred


# -------------------------------------------------------------------------------------------------
# Stage 1: forecasts against persistence


def stage1_error_sums(pred: Any, targets: Mapping[str, Any], history: Mapping[str, Any]) -> Stage1Sums:
    """Sums of one batch: `pred` a `psr_jax.decoder.Predictions`, `targets` the Stage-1 targets with their
    masks (`training_targets`), `history` the batch's ft_history / joint_effort_history / history_mask (for
    persistence). Persistence's zero displacement is `targets["displacement_zero"]`, normalize(0) in the
    displacement's own stats."""
    p = np.shape(pred.future_ft)[1]
    base = persistence_baseline(history["ft_history"], history["joint_effort_history"], history["history_mask"], p,
                                targets["displacement_zero"])
    ours, persist = prediction_sse(pred, targets), prediction_sse(base, targets)
    return Stage1Sums({t: TargetSums(ours[t][0], persist[t][0], ours[t][1]) for t in TARGETS})


def stage1_predictions(model: Any, params: Any, obs: Any, sensors: Any) -> Any:
    """The prediction decoder's output of a PSR-VLA model (the path of its `stage1_loss`, deterministic)."""
    validate_inputs(model.config, obs, sensors)
    obs = preprocess_observation(obs, model.config.pi05)
    tokens, masks = model.pi05.embed_images(params, obs)
    encoded = model.encode(params, tokens, masks, sensors)
    return model.predict(params, encoded, sensors)  # residual heads: changes from the last observed frame


def stage1_batch(model: Any, params: Any, batch: Mapping[str, Any], *, inputs: Inputs = model_inputs,
                 predict: Callable[..., Any] = stage1_predictions) -> tuple[Stage1Sums, Any]:
    """(Stage1Sums, Predictions) of one batch. The targets are scored as training scores them: with the
    task's per-channel masks (ft_mask, effort_mask: an idle arm's channels are not forecast), or the error
    would count channels the model never learnt."""
    obs, sensors = inputs(batch)
    pred = predict(model, params, obs, sensors)
    return stage1_error_sums(pred, training_targets(batch), batch), pred
