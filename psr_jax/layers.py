"""Building blocks shared by the PSR encoder, fusion and decoder: RMSNorm, masked attention, gated FFN.

Parameters are stored in float32; activations and matmuls run in the module's `dtype`; norms and the
attention softmax always run in float32 (as openpi's Gemma does).

Einsum legend:
    b  batch                 s  query tokens          t  key/value tokens
    d  query-side width      k  key/value-side width  n  attention heads
    h  head dim              f  feed-forward hidden
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

# Fan-in scaled truncated normal (LeCun), with the fan-in/out axes of the multi-axis kernels named.
_qkv_init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=0, out_axis=(1, 2))
_out_init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=(0, 1), out_axis=2)
dense_init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal")

_MASKED_LOGIT = -1e30


class RMSNorm(nn.Module):
    """x / rms(x) * (1 + scale), scale initialised to 0 (Gemma's form); computed in float32."""

    eps: float = 1e-6
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.zeros, (x.shape[-1],), jnp.float32)
        xf = x.astype(jnp.float32)
        y = xf * jax.lax.rsqrt(jnp.mean(jnp.square(xf), axis=-1, keepdims=True) + self.eps)
        return (y * (1.0 + scale)).astype(self.dtype)


class Attention(nn.Module):
    """Multi-head attention from `x_q` [b, s, d] to `x_kv` [b, t, k] with a key mask bool[b, t].

    Masked keys get zero weight. A query whose keys are all masked receives exactly zero (instead of a
    uniform average over masked keys), so fully masked inputs cannot leak into the output.
    Self-attention is `Attention(...)(x, x, mask)`; the output has the query side's width d.
    """

    num_heads: int
    head_dim: int
    dtype: Any = jnp.float32
    out_init: Any = _out_init  # pass nn.initializers.zeros to start a residual branch at identity

    @nn.compact
    def __call__(self, x_q: jax.Array, x_kv: jax.Array, kv_mask: jax.Array) -> jax.Array:
        d, k, n, h, dt = x_q.shape[-1], x_kv.shape[-1], self.num_heads, self.head_dim, self.dtype
        if kv_mask.shape != x_kv.shape[:2] or kv_mask.dtype != jnp.bool_:
            raise ValueError(
                f"Attention: kv_mask must be bool{list(x_kv.shape[:2])}, got {kv_mask.dtype}{list(kv_mask.shape)}"
            )
        wq = self.param("q", _qkv_init, (d, n, h), jnp.float32).astype(dt)
        wk = self.param("k", _qkv_init, (k, n, h), jnp.float32).astype(dt)
        wv = self.param("v", _qkv_init, (k, n, h), jnp.float32).astype(dt)
        wo = self.param("o", self.out_init, (n, h, d), jnp.float32).astype(dt)
        xq, xkv = x_q.astype(dt), x_kv.astype(dt)
        q = jnp.einsum("bsd,dnh->bsnh", xq, wq)
        key = jnp.einsum("btk,knh->btnh", xkv, wk)
        val = jnp.einsum("btk,knh->btnh", xkv, wv)
        logits = jnp.einsum("bsnh,btnh->bnst", q, key, preferred_element_type=jnp.float32) * h**-0.5
        logits = jnp.where(kv_mask[:, None, None, :], logits, _MASKED_LOGIT)
        probs = jax.nn.softmax(logits, axis=-1)
        probs = probs * jnp.any(kv_mask, axis=-1)[:, None, None, None]
        val = jnp.where(kv_mask[:, :, None, None], val, 0.0)  # 0 * NaN would leak from a masked key
        out = jnp.einsum("bnst,btnh->bsnh", probs.astype(dt), val)
        return jnp.einsum("bsnh,nhd->bsd", out, wo)


class FeedForward(nn.Module):
    """Gated-GELU feed-forward (as in Gemma): down(gelu(x W_gate) * (x W_up))."""

    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d, f, dt = x.shape[-1], self.hidden, self.dtype
        w_gate = self.param("gate", dense_init, (d, f), jnp.float32).astype(dt)
        w_up = self.param("up", dense_init, (d, f), jnp.float32).astype(dt)
        w_down = self.param("down", dense_init, (f, d), jnp.float32).astype(dt)
        x = x.astype(dt)
        hidden = nn.gelu(jnp.einsum("...d,df->...f", x, w_gate)) * jnp.einsum("...d,df->...f", x, w_up)
        return jnp.einsum("...f,fd->...d", hidden, w_down)


class ResidualDropout(nn.Module):
    """Dropout on a residual branch (rate from the config; a no-op at rate 0 or deterministic)."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        if self.rate == 0.0:
            return x
        return nn.Dropout(self.rate)(x, deterministic=deterministic)
