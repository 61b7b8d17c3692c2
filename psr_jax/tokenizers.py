"""Tokenizers of the three PSR streams (paper Sec. III-B): visual slots, F/T tokens, proprio tokens.

* Visual slots: `num_visual_slots` learned queries cross-attend to pi0.5's image tokens of all cameras
  (the SigLIP outputs after its head, as they enter pi0.5's prefix), so a fixed number of slots
  summarises 3 x 256 image tokens. A masked camera's tokens are masked keys: they cannot change the slots
  (with every camera masked the slots are the learned queries themselves).
* F/T tokens: one token per history frame, a linear map of that frame's C_ft channels.
* Proprio tokens: one token per history frame from the time-aligned joint state (padded to A, with the
  joint mask as extra input so the model knows which dims are real) and joint effort.
* Channel masks (`ft_mask` bool[b, C_ft], `effort_mask` bool[b, C_eff]; None = every channel real): a
  padded or missing channel (a one-arm robot's absent second wrist sensor, the 6 effort channels the
  sim's 14 lack under the paper's 20) is zeroed like a masked frame, so its values cannot reach a token.
* `SensorimotorEmbeddings`: the temporal embedding (one per history frame, shared by all streams so that
  F/T frame i and proprio frame i carry the same time code; visual slots get the current frame's) and
  one modality embedding per stream.

Masked inputs are replaced by zeros with `jnp.where` *before* any arithmetic, and the resulting tokens
are masked keys everywhere downstream (see `encoder.py`), so a masked frame's or padded joint's values
cannot reach any output, even if they are NaN. (Zeroing is not how the mask is honoured; the masks are.)

Einsum legend:
    b  batch        m  cameras         i  image tokens per camera     w  image-token width
    q  visual slots t  history frames  d  encoder width                a  action dim (padded joints)
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from psr_jax.config import PSRConfig
from psr_jax.layers import Attention, RMSNorm, dense_init

_embed_init = nn.initializers.normal(stddev=0.02)


class VisualSlots(nn.Module):
    """image_tokens f[b, m, i, w], image_masks bool[b, m] -> visual slots [b, q, d]."""

    config: PSRConfig

    @nn.compact
    def __call__(self, image_tokens: jax.Array, image_masks: jax.Array) -> jax.Array:
        cfg, dt = self.config, self.config.compute_dtype
        b, m, i, w = image_tokens.shape
        tokens = jnp.where(image_masks[:, :, None, None], image_tokens, 0.0)
        tokens = RMSNorm(cfg.norm_eps, dt, name="image_norm")(tokens)
        proj = self.param("image_proj", dense_init, (w, cfg.width), jnp.float32).astype(dt)
        keys = jnp.einsum("bmiw,wd->bmid", tokens, proj)
        camera = self.param("camera_embedding", _embed_init, (m, cfg.width), jnp.float32).astype(dt)
        keys = (keys + camera[None, :, None, :]).reshape(b, m * i, cfg.width)
        key_mask = jnp.repeat(image_masks, i, axis=1)  # [b, m*i]: a masked camera masks all its tokens
        slots = self.param("slots", _embed_init, (cfg.num_visual_slots, cfg.width), jnp.float32).astype(dt)
        slots = jnp.broadcast_to(slots[None], (b, *slots.shape))
        queries = RMSNorm(cfg.norm_eps, dt, name="slot_norm")(slots)
        keys = RMSNorm(cfg.norm_eps, dt, name="key_norm")(keys)
        return slots + Attention(cfg.num_heads, cfg.head_dim, dt, name="slot_attention")(queries, keys, key_mask)


class FTTokens(nn.Module):
    """ft_history f[b, t, C_ft], history_mask bool[b, t] (, ft_mask bool[b, C_ft]) -> F/T tokens [b, t, d]."""

    config: PSRConfig

    @nn.compact
    def __call__(self, ft_history: jax.Array, history_mask: jax.Array, ft_mask: jax.Array | None = None) -> jax.Array:
        cfg = self.config
        valid = history_mask[..., None] if ft_mask is None else history_mask[..., None] & ft_mask[:, None, :]
        ft = jnp.where(valid, ft_history, 0.0)
        return nn.Dense(cfg.width, dtype=cfg.compute_dtype, param_dtype=jnp.float32, kernel_init=dense_init,
                        name="frame_proj")(ft)  # fmt: skip


class ProprioTokens(nn.Module):
    """joint states f[b, t, a], efforts f[b, t, C_eff], masks -> proprio tokens [b, t, d] (one per frame)."""

    config: PSRConfig

    @nn.compact
    def __call__(
        self,
        joint_state_history: jax.Array,
        joint_effort_history: jax.Array,
        history_mask: jax.Array,
        joint_mask: jax.Array,
        effort_mask: jax.Array | None = None,
    ) -> jax.Array:
        cfg = self.config
        frame = history_mask[..., None]
        state = jnp.where(frame & joint_mask[:, None, :], joint_state_history, 0.0)
        effort = jnp.where(frame if effort_mask is None else frame & effort_mask[:, None, :], joint_effort_history, 0.0)
        joints = jnp.broadcast_to(joint_mask[:, None, :], state.shape).astype(state.dtype)
        features = jnp.concatenate([state, joints, effort], axis=-1)
        return nn.Dense(cfg.width, dtype=cfg.compute_dtype, param_dtype=jnp.float32, kernel_init=dense_init,
                        name="frame_proj")(features)  # fmt: skip


class SensorimotorEmbeddings(nn.Module):
    """Adds temporal + modality embeddings to the (visual, F/T, proprio) token streams."""

    config: PSRConfig

    @nn.compact
    def __call__(
        self, visual: jax.Array, ft: jax.Array, proprio: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        cfg, dt = self.config, self.config.compute_dtype
        temporal = self.param("temporal", _embed_init, (cfg.num_sensor_tokens, cfg.width), jnp.float32).astype(dt)
        modality = self.param("modality", _embed_init, (3, cfg.width), jnp.float32).astype(dt)
        visual = visual.astype(dt) + temporal[-1] + modality[0]  # the images are of the current frame t
        ft = ft.astype(dt) + temporal[None] + modality[1]
        proprio = proprio.astype(dt) + temporal[None] + modality[2]
        return visual, ft, proprio
