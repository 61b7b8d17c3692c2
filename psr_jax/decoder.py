"""The training-only prediction decoder (paper Sec. III-B).

"Using learned level embeddings, target-specific queries in a shared decoder cross-attend to all depths
of Z, and separate output heads produce the three predictions."

    memory  = concat_i [ Proj(Norm(z_i)) + level_i ]            [b, L*N, e]   (key mask = z_mask tiled L times)
    queries = [ft query per future step (p); effort query per future step (p); one per action dim (A)]
    decoder layer (x num_layers):  q += SelfAttn(Norm q);  q += CrossAttn(Norm q, memory);  q += FFN(Norm q)
    heads   future_ft = Head_ft(q_ft) [b, p, C_ft];  future_effort = Head_eff(q_eff) [b, p, C_eff];
            displacement = Head_disp(q_disp) [b, A]   (each displacement query emits its own dim)

Our choices: the query layout (one query per future step for the two sequences, one per action dim for
the terminal displacement, each target's queries with its own learned embeddings), the decoder width and
depth (`DecoderConfig`), a projection shared by all levels (level identity comes from the embeddings).
No separate loss is attached to any z_i: the shared decoder supervises the whole hierarchy at once.

Einsum legend:
    l  levels (encoder layers)   b  batch   n  tokens per level   d  encoder width   e  decoder width
    p  future steps   h  history frames   c  channels (history_filter)
"""

from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from psr_jax.checks import check_array
from psr_jax.config import PSRConfig
from psr_jax.history import last_observed
from psr_jax.layers import Attention, FeedForward, ResidualDropout, RMSNorm, dense_init

_query_init = nn.initializers.normal(stddev=0.02)


@flax.struct.dataclass
class Predictions:
    """The three Stage-1 targets in the normalized space (float32)."""

    future_ft: Float[Array, "b p c_ft"]
    future_effort: Float[Array, "b p c_eff"]
    displacement: Float[Array, "b a"]


class PredictionDecoder(nn.Module):
    """(z f[L, B, N, D], z_mask bool[B, N]) -> Predictions."""

    config: PSRConfig

    @nn.compact
    def __call__(
        self,
        z: Float[ArrayLike, "L B N D"],
        z_mask: Bool[ArrayLike, "B N"],
        *,
        deterministic: bool = True,
        history: tuple[Float[ArrayLike, "b h c_ft"], Float[ArrayLike, "b h c_eff"], Bool[ArrayLike, "b h"]] | None = None,
    ) -> Predictions:
        """`history` = (ft_history, joint_effort_history, history_mask), needed with `decoder.history_filter`."""
        cfg, dec, dt = self.config, self.config.decoder, self.config.compute_dtype
        b = getattr(z, "shape", (None, None))[1]
        check_array("z", z, {"L": cfg.num_layers, "B": b, "N": cfg.num_tokens, "D": cfg.width}, "float")
        check_array("z_mask", z_mask, {"B": b, "N": cfg.num_tokens}, "bool")
        z, z_mask = jnp.asarray(z), jnp.asarray(z_mask)
        levels, _, n, _ = z.shape
        e = dec.width

        proj = self.param("memory_proj", dense_init, (cfg.width, e), jnp.float32).astype(dt)
        level_emb = self.param("level_embedding", _query_init, (levels, e), jnp.float32).astype(dt)
        memory = jnp.einsum("lbnd,de->lbne", RMSNorm(cfg.norm_eps, dt, name="memory_norm")(z), proj)
        memory = memory + level_emb[:, None, None, :]
        memory = jnp.transpose(memory, (1, 0, 2, 3)).reshape(b, levels * n, e)
        memory_mask = jnp.tile(z_mask, (1, levels))

        p, a = cfg.horizon, cfg.action_dim
        q_ft = self.param("ft_queries", _query_init, (p, e), jnp.float32)
        q_eff = self.param("effort_queries", _query_init, (p, e), jnp.float32)
        q_disp = self.param("displacement_queries", _query_init, (a, e), jnp.float32)
        q = jnp.concatenate([q_ft, q_eff, q_disp], axis=0).astype(dt)
        q = jnp.broadcast_to(q[None], (b, *q.shape))
        all_queries = jnp.ones(q.shape[:2], jnp.bool_)
        memory = RMSNorm(cfg.norm_eps, dt, name="memory_key_norm")(memory)
        for i in range(dec.num_layers):
            y = RMSNorm(cfg.norm_eps, dt, name=f"self_norm_{i}")(q)
            y = Attention(dec.num_heads, dec.head_dim, dt, name=f"self_attn_{i}")(y, y, all_queries)
            q = q + ResidualDropout(cfg.dropout)(y, deterministic)
            y = RMSNorm(cfg.norm_eps, dt, name=f"cross_norm_{i}")(q)
            y = Attention(dec.num_heads, dec.head_dim, dt, name=f"cross_attn_{i}")(y, memory, memory_mask)
            q = q + ResidualDropout(cfg.dropout)(y, deterministic)
            y = FeedForward(dec.mlp_ratio * e, dt, name=f"ffn_{i}")(RMSNorm(cfg.norm_eps, dt, name=f"ffn_norm_{i}")(q))
            q = q + ResidualDropout(cfg.dropout)(y, deterministic)
        q = RMSNorm(cfg.norm_eps, jnp.float32, name="final_norm")(q)

        def head(name: str, features: int, x: jax.Array, zero: bool = False) -> jax.Array:
            # Heads run in float32: they are small and their outputs are the regression targets' scale.
            init = {"kernel_init": nn.initializers.zeros} if zero else {}
            return nn.Dense(features, dtype=jnp.float32, param_dtype=jnp.float32, name=name, **init)(x)

        # DecoderConfig.residual: the F/T and effort heads emit changes from the last observed frame,
        # zero at init (the caller adds the frame back: `losses.add_last_observed`).
        res = dec.residual
        future_ft = head("ft_head", cfg.ft_channels, q[:, :p], res)
        future_effort = head("effort_head", cfg.effort_channels, q[:, p : 2 * p], res)
        if dec.history_filter:
            # DecoderConfig.history_filter: + sum_j w[p, j] (x_j - x_last) over the valid history frames j.
            if history is None:
                raise ValueError("decoder.history_filter: the decoder needs history=(ft, effort, history_mask)")
            ft_h, eff_h, h_mask = (jnp.asarray(x) for x in history)
            check_array("history_mask", h_mask, {"b": b, "h": cfg.history}, "bool")
            w_ft = self.param("ft_history_filter", nn.initializers.zeros, (p, cfg.history), jnp.float32)
            w_eff = self.param("effort_history_filter", nn.initializers.zeros, (p, cfg.history), jnp.float32)
            future_ft = future_ft + history_filter(w_ft * dec.history_filter_scale, ft_h, h_mask)
            future_effort = future_effort + history_filter(w_eff * dec.history_filter_scale, eff_h, h_mask)
        return Predictions(
            future_ft=future_ft,
            future_effort=future_effort,
            displacement=head("displacement_head", 1, q[:, 2 * p :])[..., 0],
        )


def history_filter(
    weights: Float[ArrayLike, "p h"], values: Float[ArrayLike, "b h c"], history_mask: Bool[ArrayLike, "b h"]
) -> Float[Array, "b p c"]:
    """sum_j weights[p, j] (values[:, j] - last observed) over the frames j with history_mask True."""
    values, history_mask = jnp.asarray(values, jnp.float32), jnp.asarray(history_mask)
    change = jnp.where(history_mask[..., None], values - last_observed(values, history_mask)[:, None], 0.0)
    return jnp.einsum("ph,bhc->bpc", jnp.asarray(weights, jnp.float32), change)
