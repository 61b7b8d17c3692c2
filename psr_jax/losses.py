"""The Stage-1 objective (paper Eq. (1)), masked per-target errors and the persistence baseline.

    L_pred = alpha L_ft + beta L_eff + gamma L_disp + delta L_route

Each L_* is the mean squared error over the *valid* elements in the normalized space (Implementation
Details): future steps past the episode end (`future_mask` False) and displacement dims outside the
action mask (`displacement_mask` False) are excluded from numerator and count, and so are padded or
missing F/T and effort channels when the targets carry the optional channel masks `ft_mask` bool[b, C_ft]
/ `effort_mask` bool[b, C_eff] (schema.py; absent = every channel real). A batch with no valid element
contributes 0 for that target.

For evaluation over many batches, sum `prediction_sse`'s (sum, count) pairs and divide at the end
(averaging per-batch MSEs would weight batches with fewer valid elements too much).

Persistence baseline (paper Sec. V): repeat the last observed F/T and effort frame over the horizon and
predict zero displacement; the last observed frame is the last frame with `history_mask` True. The
displacement target is quantile-normalized with its own stats, so "zero displacement" is normalize(0)
per joint (the window's `displacement_zero`), not a literal 0.

Einsum legend: b batch, p horizon steps, c channels, a action dims (no einsums; shapes in annotations).
"""

from __future__ import annotations

from collections.abc import Mapping

import beartype
import jax
import jax.numpy as jnp
import jaxtyping
from jaxtyping import Array, ArrayLike, Bool, Float

from psr_jax.checks import check_array
from psr_jax.config import LossWeights, PSRConfig
from psr_jax.decoder import Predictions
from psr_jax.history import last_observed

typecheck = jaxtyping.jaxtyped(typechecker=beartype.beartype)

TARGETS: tuple[str, str, str] = ("ft", "effort", "displacement")
"""Metric names of the three targets."""


@typecheck
def masked_sse(
    pred: Float[ArrayLike, "..."], target: Float[ArrayLike, "..."], mask: Bool[ArrayLike, "..."]
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(sum of squared errors over valid elements, number of valid elements); `mask` broadcasts from the left.

    The mask is applied with `where`, so invalid elements contribute exactly 0 even if they are NaN.
    """
    pred, target, mask = jnp.asarray(pred), jnp.asarray(target), jnp.asarray(mask)
    if mask.ndim < pred.ndim:
        mask = mask.reshape(mask.shape + (1,) * (pred.ndim - mask.ndim))
    mask = jnp.broadcast_to(mask, pred.shape)
    err = jnp.where(mask, pred.astype(jnp.float32) - target.astype(jnp.float32), 0.0)
    return jnp.sum(jnp.square(err)), jnp.sum(mask.astype(jnp.float32))


def masked_mse(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean squared error over valid elements (0 if none)."""
    sse, count = masked_sse(pred, target, mask)
    return sse / jnp.maximum(count, 1.0)


def check_targets(targets: Mapping[str, jax.Array], batch: int, horizon: int, ft: int, eff: int, a: int) -> None:
    """Validate the five target keys of psr_jax/data/schema.py (TARGET_KEYS)."""
    for key in ("future_ft", "future_effort", "future_mask", "displacement", "displacement_mask"):
        if key not in targets:
            raise ValueError(f"batch targets: missing key {key!r}; got keys {sorted(targets)}")
    check_array("future_ft", targets["future_ft"], {"B": batch, "p": horizon, "C_ft": ft}, "float")
    check_array("future_effort", targets["future_effort"], {"B": batch, "p": horizon, "C_eff": eff}, "float")
    check_array("future_mask", targets["future_mask"], {"B": batch, "p": horizon}, "bool")
    check_array("displacement", targets["displacement"], {"B": batch, "A": a}, "float")
    check_array("displacement_mask", targets["displacement_mask"], {"B": batch, "A": a}, "bool")
    for key, dim, size in (("ft_mask", "C_ft", ft), ("effort_mask", "C_eff", eff)):
        if targets.get(key) is not None:
            check_array(key, targets[key], {"B": batch, dim: size}, "bool")


def _future_mask(targets: Mapping[str, jax.Array], channel_key: str) -> jax.Array:
    """future_mask bool[b, p], and with a channel mask bool[b, c] in the targets their product bool[b, p, c]."""
    mask = jnp.asarray(targets["future_mask"])
    if targets.get(channel_key) is None:
        return mask
    return mask[:, :, None] & jnp.asarray(targets[channel_key])[:, None, :]


def _check_against(pred: Predictions, targets: Mapping[str, jax.Array]) -> None:
    b, p, ft = pred.future_ft.shape
    check_targets(targets, b, p, ft, pred.future_effort.shape[-1], pred.displacement.shape[-1])


def prediction_sse(pred: Predictions, targets: Mapping[str, jax.Array]) -> dict[str, tuple[jax.Array, jax.Array]]:
    """Per target: (sum of squared errors, valid count), for aggregation over an evaluation set."""
    _check_against(pred, targets)
    return {
        "ft": masked_sse(pred.future_ft, targets["future_ft"], _future_mask(targets, "ft_mask")),
        "effort": masked_sse(pred.future_effort, targets["future_effort"], _future_mask(targets, "effort_mask")),
        "displacement": masked_sse(pred.displacement, targets["displacement"], targets["displacement_mask"]),
    }


def prediction_mse(pred: Predictions, targets: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Per target: masked MSE in the normalized space (keys `ft`, `effort`, `displacement`)."""
    return {k: sse / jnp.maximum(n, 1.0) for k, (sse, n) in prediction_sse(pred, targets).items()}


def stage1_loss(
    pred: Predictions,
    batch_targets: Mapping[str, jax.Array],
    route_loss: jax.Array,
    config: PSRConfig | LossWeights,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Eq. (1): (L_pred, metrics) with metrics `loss`, `mse/ft`, `mse/effort`, `mse/displacement`, `route_loss`."""
    w = config.loss if isinstance(config, PSRConfig) else config
    mse = prediction_mse(pred, batch_targets)
    route_loss = jnp.asarray(route_loss, jnp.float32)
    loss = w.alpha * mse["ft"] + w.beta * mse["effort"] + w.gamma * mse["displacement"] + w.delta * route_loss
    metrics = {"loss": loss, "route_loss": route_loss, **{f"mse/{k}": v for k, v in mse.items()}}
    return loss, metrics


def persistence_baseline(
    ft_history: jax.Array, joint_effort_history: jax.Array, history_mask: jax.Array, p: int,
    displacement_zero: Float[ArrayLike, "b a"],
) -> Predictions:
    """Repeat the last observed F/T and effort over p steps; zero terminal displacement, i.e. the
    normalized zero `displacement_zero` [b, A] (the batch key of that name)."""
    b, h, _ = ft_history.shape
    check_array("history_mask", history_mask, {"B": b, "h": h}, "bool")
    check_array("joint_effort_history", joint_effort_history, {"B": b, "h": h, "C_eff": None}, "float")
    check_array("displacement_zero", displacement_zero, {"B": b, "A": None}, "float")
    history_mask = jnp.asarray(history_mask)
    ft = last_observed(jnp.asarray(ft_history, jnp.float32), history_mask)
    eff = last_observed(jnp.asarray(joint_effort_history, jnp.float32), history_mask)
    return Predictions(
        future_ft=jnp.broadcast_to(ft[:, None], (b, p, ft.shape[-1])),
        future_effort=jnp.broadcast_to(eff[:, None], (b, p, eff.shape[-1])),
        displacement=jnp.asarray(displacement_zero, jnp.float32),
    )


def add_last_observed(
    pred: Predictions, ft_history: jax.Array, joint_effort_history: jax.Array, history_mask: jax.Array
) -> Predictions:
    """`DecoderConfig.residual`: F/T and effort predictions as changes from the last observed frame, made
    absolute (the displacement is predicted as is). Zero changes give exactly the persistence baseline."""
    history_mask = jnp.asarray(history_mask)
    ft = last_observed(jnp.asarray(ft_history, jnp.float32), history_mask)
    eff = last_observed(jnp.asarray(joint_effort_history, jnp.float32), history_mask)
    return Predictions(future_ft=pred.future_ft + ft[:, None], future_effort=pred.future_effort + eff[:, None],
                       displacement=pred.displacement)
