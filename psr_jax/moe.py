"""Top-k mixture-of-experts feed-forward with expert capacity (GShard routing; paper Sec. III-C).

The visual and F/T streams of the fusion layers replace their dense FFN with this layer: four gated-GELU
experts, Top-2 routing with renormalised gates, and a fixed per-expert capacity. Only the selected
experts run: tokens are *gathered* into per-expert capacity buffers [g, e, c, d], the experts run one
batched matmul over their buffers, and the outputs are gathered back and gate-weighted. This costs
O(tokens x k x d) for dispatch/combine (integer index tables, no one-hot dispatch tensor of size
tokens x e x c), so the layer's FLOPs are ~ top_k * capacity_factor / num_experts of evaluating all
experts on all tokens (`bench/moe.py` measures it).

Routing happens in float32 whatever the compute dtype (router weights, logits, softmax, gates).

Not GShard's random second-expert dispatch: GShard sends a token to its 2nd choice only at random, with a
probability that grows with that gate (2 g_2 of the renormalized gates in its reference code), to save
capacity. Here the 2nd choice is always dispatched (deterministic Top-2, as the paper's "Top-2
routing" reads and as Switch/ST-MoE-style top-k implementations do); only capacity drops a choice. Routing therefore draws no random numbers, and a
batch-1 serving call routes exactly as batched evaluation does.

GShard priority, worked example (top-2 of 4 experts, 4 tokens in one group, capacity c = 2):

    token : (1st choice, 2nd choice)      t0:(e0,e1)  t1:(e0,e2)  t2:(e0,e1)  t3:(e1,e0)
    pass 1, all 1st choices in token order: t0->e0@0, t1->e0@1, t2->e0@2 DROP, t3->e1@0
    pass 2, all 2nd choices in token order: t0->e1@1, t1->e2@0, t2->e1@2 DROP, t3->e0@3 DROP

  i.e. position = (running count of earlier assignments to the same expert in the order
  [all 1st choices; all 2nd choices]), and an assignment is kept iff position < c. This is a cumsum over
  the flattened [k * s] order. A token with both choices dropped (t2) gets zero from the layer and passes
  through the surrounding residual unchanged; a token with one kept choice (t3) gets that expert's output
  times its (not re-normalised) gate. Masked tokens (padding, frames before the episode start) are never
  routed: they take no capacity, count in no statistic, and get zero.

Auxiliary losses (pooled over the valid tokens of all groups of one layer):
    load balance (Switch form)  E * sum_e f_e * P_e,  f_e = fraction of tokens whose 1st choice is e,
                                                       P_e = mean router probability of e
    router z-loss (ST-MoE)      mean_tokens logsumexp(logits)^2
    route loss of the layer     load balance + z-loss (equal weights, Sec. III-C)

Einsum legend:
    g  routing groups      s  tokens per group     d  model width       f  expert hidden
    e  experts             c  expert capacity      k  routing choice (0 = 1st, 1 = 2nd, ...)
"""

from __future__ import annotations

import math
from typing import Any

import beartype
import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import jaxtyping
from jaxtyping import Array, Bool, Float, Int

_expert_init = nn.initializers.variance_scaling(
    1.0, "fan_in", "truncated_normal", in_axis=-2, out_axis=-1, batch_axis=(0,)
)
_router_init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal")
typecheck = jaxtyping.jaxtyped(typechecker=beartype.beartype)


def expert_capacity(tokens_per_group: int, num_experts: int, top_k: int, capacity_factor: float) -> int:
    """Slots per expert per group: ceil(capacity_factor * top_k * s / e), within [1, s].

    More than s slots are never useful: a token picks each expert at most once.
    """
    cap = math.ceil(capacity_factor * top_k * tokens_per_group / num_experts)
    return max(1, min(cap, tokens_per_group))


@flax.struct.dataclass
class Routing:
    """The routing decision of one layer; every field is per (group, token, choice)."""

    expert_index: Int[Array, "g s k"]  # chosen expert, 1st choice first
    gate: Float[Array, "g s k"]  # renormalised gate: top-k probabilities divided by their sum
    position: Int[Array, "g s k"]  # slot in that expert's capacity buffer (GShard priority order)
    kept: Bool[Array, "g s k"]  # valid token and position < capacity
    probs: Float[Array, "g s e"]  # router softmax (float32)


@flax.struct.dataclass
class MoEStats:
    """Auxiliary losses and diagnostics of one MoE layer (float32 scalars, `expert_load` is [e])."""

    load_balance_loss: Float[Array, ""]
    router_z_loss: Float[Array, ""]
    expert_load: Float[Array, " e"]  # fraction of the kept assignments that went to each expert
    dropped_fraction: Float[Array, ""]  # dropped / all assignments of valid tokens
    router_entropy: Float[Array, ""]  # mean over valid tokens of the router distribution's entropy

    @property
    def route_loss(self) -> jax.Array:
        """L_route of this layer (Sec. III-C): load balance + z-loss, equally weighted."""
        return self.load_balance_loss + self.router_z_loss


@typecheck
def route(
    logits: Float[Array, "g s e"],
    token_mask: Bool[Array, "g s"],
    top_k: int,
    capacity: int,
    *,
    renormalize: bool = True,
    confidence_priority: bool = False,
) -> Routing:
    """Top-k routing with GShard capacity priority (see module docstring).

    `renormalize=False` keeps the raw top-k router probabilities as gates (Switch / V-MoE: with top-1 the
    gate is the chosen expert's probability, so the router gets a gradient from the task loss).
    `confidence_priority=True` is V-MoE's batch-prioritized routing: within a group, tokens claim capacity
    in decreasing order of their 1st-choice probability instead of token order (choices stay choice-major).
    """
    g, s, e = logits.shape
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    top_p, expert_index = jax.lax.top_k(probs, top_k)
    gate = top_p / jnp.sum(top_p, axis=-1, keepdims=True) if renormalize else top_p
    choice = jax.nn.one_hot(expert_index, e, dtype=jnp.int32) * token_mask[:, :, None, None]  # [g,s,k,e]
    if confidence_priority:
        # Stable sort, so equally confident tokens keep token order; padding never claims capacity anyway.
        perm = jnp.argsort(-top_p[..., 0], axis=-1, stable=True)  # [g, s]: rank -> token
        choice = jnp.take_along_axis(choice, perm[:, :, None, None], axis=1)
    # Priority order [all 1st choices in (priority) token order; all 2nd choices; ...]: flatten choice-major.
    order = jnp.transpose(choice, (0, 2, 1, 3)).reshape(g, top_k * s, e)
    running = jnp.cumsum(order, axis=1) - 1
    position = jnp.sum(running * order, axis=-1).reshape(g, top_k, s).transpose(0, 2, 1)
    if confidence_priority:
        inverse = jnp.argsort(perm, axis=-1)  # token -> rank
        position = jnp.take_along_axis(position, inverse[:, :, None], axis=1)
    kept = token_mask[:, :, None] & (position < capacity)
    return Routing(expert_index=expert_index, gate=gate, position=position, kept=kept, probs=probs)


def _slots(routing: Routing, capacity: int, num_experts: int) -> jax.Array:
    """Flat buffer slot e * c + position of every kept assignment; dropped ones go to slot e * c (trash)."""
    return jnp.where(routing.kept, routing.expert_index * capacity + routing.position, num_experts * capacity)


def dispatch(
    x: Float[Array, "g s d"], routing: Routing, num_experts: int, capacity: int
) -> Float[Array, "g e c d"]:
    """Gather each expert's tokens into its capacity buffer; empty slots hold zeros."""
    g, s, d = x.shape
    slots = _slots(routing, capacity, num_experts)  # [g,s,k]
    token_id = jnp.broadcast_to(jnp.arange(s, dtype=jnp.int32)[None, :, None], slots.shape)
    # table[g, slot] = token filling it, or s (no such row: gathers zeros) if empty. Duplicate writes hit only the trash slot.
    table = jnp.full((g, num_experts * capacity + 1), s, dtype=jnp.int32)
    table = table.at[jnp.arange(g)[:, None, None], slots].set(token_id)[:, :-1]
    # Row s does not exist: an empty slot's out-of-range gather is filled with zeros.
    buffers = jax.vmap(lambda xg, t: jnp.take(xg, t, axis=0, mode="fill", fill_value=0))(x, table)  # [g, e*c, d]
    return buffers.reshape(g, num_experts, capacity, d)


def combine(y: Float[Array, "g e c d"], routing: Routing) -> Float[Array, "g s d"]:
    """Gather every token's kept expert outputs back and weight them by their gates."""
    g, e, c, d = y.shape
    slots = _slots(routing, c, e)  # [g,s,k]
    # The trash slot e * c is out of range: a dropped assignment's gather is filled with zeros.
    gathered = jax.vmap(lambda yg, sl: jnp.take(yg, sl, axis=0, mode="fill", fill_value=0))(y.reshape(g, e * c, d), slots)
    weight = jnp.where(routing.kept, routing.gate, 0.0).astype(y.dtype)
    return jnp.einsum("gskd,gsk->gsd", gathered, weight)


@typecheck
def moe_stats(logits: Float[Array, "g s e"], routing: Routing, token_mask: Bool[Array, "g s"]) -> MoEStats:
    """Aux losses and diagnostics over the valid tokens (see module docstring for the formulas).

    Every statistic is a masked sum over the tokens, so all of them come from one reduction of a per-token
    feature vector (one compiled kernel instead of one per statistic: docs/compile.md)."""
    e = logits.shape[-1]
    top_k = routing.expert_index.shape[-1]
    m = token_mask.astype(jnp.float32)
    first = jax.nn.one_hot(routing.expert_index[..., 0], e, dtype=jnp.float32)  # [g, s, e]
    kept = jnp.sum(jax.nn.one_hot(routing.expert_index, e, dtype=jnp.float32) * routing.kept[..., None], axis=2)
    lse = jax.nn.logsumexp(logits.astype(jnp.float32), axis=-1)
    entropy = jnp.sum(jax.scipy.special.entr(routing.probs), axis=-1)
    per_token = [first * m[..., None], routing.probs * m[..., None], kept, (jnp.square(lse) * m)[..., None],
                 (entropy * m)[..., None], m[..., None]]  # fmt: skip
    sums = jnp.sum(jnp.concatenate(per_token, axis=-1), axis=(0, 1))
    first_sum, p_sum, kept_sum = sums[:e], sums[e : 2 * e], sums[2 * e : 3 * e]
    z_sum, entropy_sum, n_tokens = sums[3 * e], sums[3 * e + 1], sums[3 * e + 2]
    n_valid = jnp.maximum(n_tokens, 1.0)
    load_balance = e * jnp.sum((first_sum / n_valid) * (p_sum / n_valid))
    n_kept = jnp.sum(kept_sum)
    n_assign = n_tokens * top_k
    return MoEStats(
        load_balance_loss=load_balance,
        router_z_loss=z_sum / n_valid,
        expert_load=kept_sum / jnp.maximum(n_kept, 1.0),
        dropped_fraction=(n_assign - n_kept) / jnp.maximum(n_assign, 1.0),
        router_entropy=entropy_sum / n_valid,
    )


def expert_ffn(buffers: jax.Array, w_gate: jax.Array, w_up: jax.Array, w_down: jax.Array) -> jax.Array:
    """Each expert's gated-GELU FFN on its own buffer: [g, e, c, d] -> [g, e, c, d]."""
    hidden = nn.gelu(jnp.einsum("gecd,edf->gecf", buffers, w_gate))
    hidden = hidden * jnp.einsum("gecd,edf->gecf", buffers, w_up)
    return jnp.einsum("gecf,efd->gecd", hidden, w_down)


class MoEFeedForward(nn.Module):
    """Top-k-of-E gated-GELU experts with capacity; returns (output [g, s, d], MoEStats).

    Input tokens are [g, s, d]: one routing group per leading index (the encoder passes one group per
    example and stream). Parameters: `router` f32[d, e], `gate`/`up` [e, d, f], `down` [e, f, d].
    """

    num_experts: int
    top_k: int
    hidden: int
    capacity_factor: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, token_mask: jax.Array) -> tuple[jax.Array, MoEStats]:
        if x.ndim != 3 or token_mask.shape != x.shape[:2] or token_mask.dtype != jnp.bool_:
            raise ValueError(
                f"MoEFeedForward: expected x float[g, s, d] and token_mask bool[g, s]; got x {x.dtype}"
                f"{list(x.shape)}, token_mask {token_mask.dtype}{list(token_mask.shape)}"
            )
        x, token_mask = jnp.asarray(x), jnp.asarray(token_mask)
        g, s, d = x.shape
        e, f, dt = self.num_experts, self.hidden, self.dtype
        capacity = expert_capacity(s, e, self.top_k, self.capacity_factor)
        # The router always runs in float32 (routing decisions must not flip with the compute dtype).
        w_router = self.param("router", _router_init, (d, e), jnp.float32)
        logits = jnp.einsum("gsd,de->gse", x.astype(jnp.float32), w_router)
        routing = route(logits, token_mask, self.top_k, capacity)
        w_gate = self.param("gate", _expert_init, (e, d, f), jnp.float32).astype(dt)
        w_up = self.param("up", _expert_init, (e, d, f), jnp.float32).astype(dt)
        w_down = self.param("down", _expert_init, (e, f, d), jnp.float32).astype(dt)
        buffers = dispatch(x.astype(dt), routing, e, capacity)
        y = combine(expert_ffn(buffers, w_gate, w_up, w_down), routing)
        return y, moe_stats(logits, routing, token_mask)
