"""The bottleneck exchange of the fusion layers (paper Eq. (2), after Nagrani et al.'s attention bottlenecks).

    b~_i = b_i + CA_{b<-x}(b_i, x_i, x_i)           bottleneck queries gather from all modality tokens
    z_i  = x_i + g_i * CA_{x<-b}(x_i, b~_i, b~_i)   modality tokens read the gathered context back

with x_i = [v_i; f_i; p_i] the concatenated streams after this layer's per-stream blocks and
g_i = sigmoid(eta_i) a learned scalar gate (eta_i initialised to `PSRConfig.fusion_gate_init`). Both
cross-attentions are pre-norm (RMSNorm on queries and keys; our choice). Masked modality tokens (history
frames before the episode start) are masked keys of CA_{b<-x}, so they cannot reach the bottleneck.

How bottleneck tokens are carried (our choice, documented in `encoder.py` too): the first fusion layer
starts from a learned [n_b, d] parameter broadcast over the batch; every later fusion layer starts from
the previous layer's b~ (the bottleneck is a workspace that accumulates across the fusion depths, as in
MBT). Bottleneck tokens are *not* part of z: Eq. (2) defines z_i on the modality tokens only, so every
z_i has the same N tokens (slots + F/T + proprio) in the same order.

Einsum legend: none (composition only).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from psr_jax.config import PSRConfig
from psr_jax.layers import Attention, ResidualDropout, RMSNorm


class BottleneckExchange(nn.Module):
    """(x f[b, n, d], x_mask bool[b, n], bottleneck f[b, n_b, d]) -> (z f[b, n, d], b~ f[b, n_b, d])."""

    config: PSRConfig

    @nn.compact
    def __call__(
        self, x: jax.Array, x_mask: jax.Array, bottleneck: jax.Array, deterministic: bool
    ) -> tuple[jax.Array, jax.Array]:
        cfg, dt = self.config, self.config.compute_dtype
        x_norm = RMSNorm(cfg.norm_eps, dt, name="x_norm")(x)
        b_norm = RMSNorm(cfg.norm_eps, dt, name="b_norm")(bottleneck)
        gathered = Attention(cfg.num_heads, cfg.head_dim, dt, name="ca_b_from_x")(b_norm, x_norm, x_mask)
        b_tilde = bottleneck + ResidualDropout(cfg.dropout)(gathered, deterministic)
        bt_norm = RMSNorm(cfg.norm_eps, dt, name="b_tilde_norm")(b_tilde)
        all_b = jnp.ones(b_tilde.shape[:2], jnp.bool_)
        returned = Attention(cfg.num_heads, cfg.head_dim, dt, name="ca_x_from_b")(x_norm, bt_norm, all_b)
        eta = self.param("gate", nn.initializers.constant(cfg.fusion_gate_init), (), jnp.float32)
        g = jax.nn.sigmoid(eta).astype(dt)
        z = x + g * ResidualDropout(cfg.dropout)(returned, deterministic)
        return z, b_tilde
