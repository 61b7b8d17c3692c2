"""The SigLIP ViT image encoder as pi0.5 runs it (big_vision ViT, openpi's settings).

Patch embedding by a strided convolution and a learned position embedding, both in float32; pre-LN
encoder blocks (multi-head self-attention, then a GELU MLP) scanned over a leading depth axis
(`Transformer/encoderblock/...`), a final `encoder_norm`, no pooling, and a `head` Dense that maps every
patch token to the PaliGemma width (zero-initialised in a fresh model). The flax layers used here
(Conv, LayerNorm, MultiHeadDotProductAttention, Dense) are the ones openpi's module uses, so parameter
names and numerics match it.

Shapes: images (B, Hi, Wi, 3) in [-1, 1]; tokens (B, P, D_out) with P = (Hi / ph) * (Wi / pw).
Legend for the einsum-free code: B batch, P patch tokens, W SigLIP width, D_out PaliGemma width.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from openpi_bridge.config import SiglipConfig


class _MlpBlock(nn.Module):
    mlp_dim: int
    dtype_mm: Any

    @nn.compact
    def __call__(self, x):
        inits = {"kernel_init": nn.initializers.xavier_uniform(), "bias_init": nn.initializers.normal(stddev=1e-6)}
        width = x.shape[-1]
        x = nn.Dense(self.mlp_dim, dtype=self.dtype_mm, **inits)(x)
        x = nn.gelu(x)
        return nn.Dense(width, dtype=self.dtype_mm, **inits)(x)


class _EncoderBlock(nn.Module):
    """x + MHSA(LN(x)), then x + MLP(LN(x)). Returns (x, None) to serve as an `nn.scan` body."""

    mlp_dim: int
    num_heads: int
    dtype_mm: Any

    @nn.compact
    def __call__(self, x, _):
        y = nn.LayerNorm(dtype=self.dtype_mm)(x)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads,
            kernel_init=nn.initializers.xavier_uniform(),
            deterministic=True,
            dtype=self.dtype_mm,
        )(y, y)
        x = x + y
        y = nn.LayerNorm(dtype=self.dtype_mm)(x)
        x = x + _MlpBlock(mlp_dim=self.mlp_dim, dtype_mm=self.dtype_mm, name="MlpBlock_0")(y)
        return x, None


class _Encoder(nn.Module):
    depth: int
    mlp_dim: int
    num_heads: int
    dtype_mm: Any
    remat: bool

    @nn.compact
    def __call__(self, x):
        block = _EncoderBlock
        if self.remat:
            block = nn.remat(block, prevent_cse=False, policy=jax.checkpoint_policies.nothing_saveable)
        stack = nn.scan(
            block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=nn.broadcast,
            length=self.depth,
        )
        x, _ = stack(name="encoderblock", mlp_dim=self.mlp_dim, num_heads=self.num_heads, dtype_mm=self.dtype_mm)(x, None)
        return nn.LayerNorm(name="encoder_norm", dtype=self.dtype_mm)(x)


class Siglip(nn.Module):
    """SigLIP with a per-token head to `out_width` (pi0.5: the PaliGemma width)."""

    config: SiglipConfig
    out_width: int
    dtype_mm: Any = "float32"  # matmul/activation dtype of the encoder and head
    remat: bool = True

    @nn.compact
    def __call__(self, image: Float[Array, "B Hi Wi 3"]) -> Float[Array, "B P D_out"]:
        cfg = self.config
        # Patch extraction and position embedding in float32 (as openpi does), then the compute dtype.
        image = jnp.asarray(image, jnp.float32)
        x = nn.Conv(
            cfg.width, cfg.patch_size, strides=cfg.patch_size, padding="VALID", name="embedding", dtype=jnp.float32
        )(image)
        n, h, w, c = x.shape
        x = jnp.reshape(x, (n, h * w, c))
        pos = self.param("pos_embedding", nn.initializers.normal(stddev=1 / np.sqrt(c)), (1, h * w, c), jnp.float32)
        x = (x + pos).astype(self.dtype_mm)
        x = _Encoder(
            depth=cfg.depth,
            mlp_dim=cfg.mlp_dim,
            num_heads=cfg.num_heads,
            dtype_mm=self.dtype_mm,
            remat=self.remat,
            name="Transformer",
        )(x)
        return nn.Dense(self.out_width, dtype=self.dtype_mm, kernel_init=nn.initializers.zeros, name="head")(x)
