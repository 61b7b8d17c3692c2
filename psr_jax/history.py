"""The last observed frame of a masked sensor history (the history H_t of Sec. III-A).

One rule, read by the prediction decoder (`history_filter`, changes from the last frame), the Stage-1
losses (the persistence baseline, the residual heads' `add_last_observed`) and the baselines (ForceVLA's
"F/T now"): the last frame with `history_mask` True, zeros for an example with no valid frame.

Shape letters: b batch, h history frames, c channels.
"""

from __future__ import annotations

import beartype
import jax.numpy as jnp
import jaxtyping
from jaxtyping import Array, ArrayLike, Bool, Float

typecheck = jaxtyping.jaxtyped(typechecker=beartype.beartype)


@typecheck
def last_observed(values: Float[ArrayLike, "b h c"], history_mask: Bool[ArrayLike, "b h"]) -> Float[Array, "b c"]:
    """The last frame with history_mask True (zeros for an example with no valid frame)."""
    values, history_mask = jnp.asarray(values), jnp.asarray(history_mask)
    h = history_mask.shape[1]
    last = h - 1 - jnp.argmax(history_mask[:, ::-1], axis=1)  # index of the last True
    picked = jnp.take_along_axis(values, last[:, None, None], axis=1)[:, 0]
    return jnp.where(jnp.any(history_mask, axis=1)[:, None], picked, 0.0)
