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
    """x f[b, s, d], mask bool[b, s] -> (x' f[b, s, d], MoEStats or None).

    The two residual sublayers are also methods of their own (`attend`, `feed_forward`), so the encoder can
    run the same parameters of several streams batched (`encoder.py`: attention of all three streams in
    one vmapped call, the visual and F/T MoE in another)."""

    config: PSRConfig
    use_moe: bool = False

    def setup(self):
        cfg, dt = self.config, self.config.compute_dtype
        self.attn_norm = RMSNorm(cfg.norm_eps, dt)
        self.attn = Attention(cfg.num_heads, cfg.head_dim, dt)
        self.ffn_norm = RMSNorm(cfg.norm_eps, dt)
        if self.use_moe:
            moe = cfg.moe
            self.moe = MoEFeedForward(moe.num_experts, moe.top_k, cfg.mlp_dim, moe.capacity_factor, dt)
        else:
            self.ffn = FeedForward(cfg.mlp_dim, dt)
        self.attn_dropout = ResidualDropout(cfg.dropout)
        self.ffn_dropout = ResidualDropout(cfg.dropout)

    def attend(self, x: jax.Array, mask: jax.Array, deterministic: bool) -> jax.Array:
        """x <- x + Attn(Norm(x), Norm(x), mask)."""
        y = self.attn_norm(x)
        return x + self.attn_dropout(self.attn(y, y, mask), deterministic)

    def feed_forward(
        self, x: jax.Array, mask: jax.Array, deterministic: bool, capacity: int | jax.Array | None = None
    ) -> tuple[jax.Array, MoEStats | None]:
        """x <- x + FFN(Norm(x)); `capacity` caps the MoE's kept slots per expert (see MoEFeedForward)."""
        y = self.ffn_norm(x)
        stats = None
        if self.use_moe:
            y, stats = self.moe(y, mask, capacity=capacity)
        else:
            y = self.ffn(y)
        return x + self.ffn_dropout(y, deterministic), stats

    def __call__(self, x: jax.Array, mask: jax.Array, deterministic: bool) -> tuple[jax.Array, MoEStats | None]:
        return self.feed_forward(self.attend(x, mask, deterministic), mask, deterministic)
