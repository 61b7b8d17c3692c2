"""One pre-norm Transformer block over one token stream: self-attention, then a dense or MoE FFN.

Used for every encoder layer (paper Sec. III-C): the modality-independent layers run one block per
stream (each stream attends only within itself); the fusion layers run one block per stream with a
Top-2-of-4 MoE FFN in the visual and F/T streams and a dense FFN in the proprio stream; the refinement
layer runs one block over all tokens together.

    x <- x + Attn(Norm(x), Norm(x), mask)
    x <- x + FFN(Norm(x))        FFN = gated GELU, or MoEFeedForward with one routing group per example

`mask` bool[b, s] marks real tokens: masked tokens are never attention keys and are never routed to an
expert (they take no capacity and count in no MoE statistic), so they cannot influence real tokens.

Einsum legend: none (composition only).
"""

from __future__ import annotations

import flax.linen as nn
import jax

from psr_jax.config import PSRConfig
from psr_jax.layers import Attention, FeedForward, ResidualDropout, RMSNorm
from psr_jax.moe import MoEFeedForward, MoEStats


class StreamBlock(nn.Module):
    """x f[b, s, d], mask bool[b, s] -> (x' f[b, s, d], MoEStats or None)."""

    config: PSRConfig
    use_moe: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array, deterministic: bool) -> tuple[jax.Array, MoEStats | None]:
        cfg, dt = self.config, self.config.compute_dtype
        y = RMSNorm(cfg.norm_eps, dt, name="attn_norm")(x)
        y = Attention(cfg.num_heads, cfg.head_dim, dt, name="attn")(y, y, mask)
        x = x + ResidualDropout(cfg.dropout)(y, deterministic)
        y = RMSNorm(cfg.norm_eps, dt, name="ffn_norm")(x)
        stats = None
        if self.use_moe:
            moe = cfg.moe
            y, stats = MoEFeedForward(moe.num_experts, moe.top_k, cfg.mlp_dim, moe.capacity_factor, dt, name="moe")(
                y, mask
            )
        else:
            y = FeedForward(cfg.mlp_dim, dt, name="ffn")(y)
        x = x + ResidualDropout(cfg.dropout)(y, deterministic)
        return x, stats
