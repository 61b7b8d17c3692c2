"""The PSR encoder (paper Sec. III-B/C): six layers whose outputs Z = [z1..z6] form the hierarchy.

    tokens      visual slots v (q)  |  F/T tokens f (h)  |  proprio tokens p (h)     (+ temporal/modality emb.)
    layers 1-2  modality-independent: one StreamBlock per stream, each attends only within itself
    layers 3-5  fusion: one StreamBlock per stream (visual & F/T FFN = Top-2-of-4 MoE, proprio dense),
                then the bottleneck exchange of Eq. (2) over x = [v; f; p]
    layer 6     refinement: one StreamBlock over all N tokens together (dense FFN)

z_i is the full token set after layer i, in the order [visual slots; F/T tokens; proprio tokens], so
every z_i is [B, N, D] with N = num_visual_slots + 2 h. Bottleneck tokens are not part of z (Eq. (2) defines
z_i on the modality tokens; the bottleneck is a workspace): the first fusion layer starts from a learned
bottleneck, each later fusion layer from the previous one's b~ (see `fusion.py`).

`z_mask` bool[B, N] is the key mask for attending into z: slots are always True (with every camera
masked they are the learned queries), F/T and proprio tokens of frames before the episode start are
False, and so is every F/T token of an example without any real F/T channel (`ft_mask` all False: the
whole F/T stream is missing, e.g. a dataset without wrist sensors). `route_loss` is the mean over the MoE layers (2 per fusion layer) of load-balance + z-loss
(Sec. III-C). `metrics` holds, per MoE layer `moe/<layer>/<stream>/...`: `expert_load` [E],
`dropped_fraction`, `router_entropy`, `load_balance_loss`, `router_z_loss`.

Inputs (checked before tracing; B = batch, M = cameras, T = image tokens per camera, W = image width):
    image_tokens          float[B, M, T, W]   pi0.5 SigLIP tokens after the head (prefix image tokens)
    image_masks           bool[B, M]
    ft_history            float[B, h, C_ft]
    joint_state_history   float[B, h, A]
    joint_effort_history  float[B, h, C_eff]
    history_mask          bool[B, h]
    joint_mask            bool[B, A] or bool[A]
    ft_mask               bool[B, C_ft] or bool[C_ft]     optional (None: every channel real)
    effort_mask           bool[B, C_eff] or bool[C_eff]   optional (None: every channel real)

Padded or missing channels (False in `ft_mask` / `effort_mask`) cannot change any output, whatever they
hold (see `tokenizers.py`).

Einsum legend: none (composition only); streams concatenate along the token axis.
"""

from __future__ import annotations

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from psr_jax.checks import check_array
from psr_jax.config import PSRConfig
from psr_jax.fusion import BottleneckExchange
from psr_jax.moe import MoEStats
from psr_jax.streams import StreamBlock
from psr_jax.tokenizers import FTTokens, ProprioTokens, SensorimotorEmbeddings, VisualSlots

STREAMS: tuple[str, str, str] = ("visual", "ft", "proprio")
"""Stream names, in z's token order."""
_MOE_STREAMS = ("visual", "ft")  # paper: MoE FFN in the visual and F/T streams; proprio stays dense


@flax.struct.dataclass
class EncoderOutput:
    z: Float[Array, "l b n d"]  # z1..z6 stacked (compute dtype)
    z_mask: Bool[Array, "b n"]  # key mask into z
    route_loss: Float[Array, ""]  # L_route, float32
    metrics: dict[str, jax.Array]  # per-MoE-layer routing diagnostics (float32)


def check_encoder_inputs(
    config: PSRConfig,
    image_tokens: jax.Array,
    image_masks: jax.Array,
    ft_history: jax.Array,
    joint_state_history: jax.Array,
    joint_effort_history: jax.Array,
    history_mask: jax.Array,
    joint_mask: jax.Array,
    ft_mask: jax.Array | None = None,
    effort_mask: jax.Array | None = None,
) -> None:
    """Validate every encoder input against the config; errors name the key, expected and actual."""
    c = config
    b = getattr(image_tokens, "shape", (None,))[0]
    check_array(
        "image_tokens",
        image_tokens,
        {"B": b, "N_cam": c.num_cameras, "T_img": c.image_tokens_per_camera, "W_img": c.image_token_width},
        "float",
    )
    check_array("image_masks", image_masks, {"B": b, "N_cam": c.num_cameras}, "bool")
    check_array("ft_history", ft_history, {"B": b, "h": c.history, "C_ft": c.ft_channels}, "float")
    check_array("joint_state_history", joint_state_history, {"B": b, "h": c.history, "A": c.action_dim}, "float")
    check_array(
        "joint_effort_history", joint_effort_history, {"B": b, "h": c.history, "C_eff": c.effort_channels}, "float"
    )
    check_array("history_mask", history_mask, {"B": b, "h": c.history}, "bool")
    if getattr(joint_mask, "ndim", None) == 1:
        check_array("joint_mask", joint_mask, {"A": c.action_dim}, "bool")
    else:
        check_array("joint_mask", joint_mask, {"B": b, "A": c.action_dim}, "bool")
    for name, mask, dim, size in (("ft_mask", ft_mask, "C_ft", c.ft_channels), ("effort_mask", effort_mask, "C_eff", c.effort_channels)):
        if mask is None:
            continue
        check_array(name, mask, {dim: size} if getattr(mask, "ndim", None) == 1 else {"B": b, dim: size}, "bool")


def channel_mask(mask: jax.Array | None, batch: int, channels: int) -> jax.Array:
    """A channel mask as bool[B, C] (None: every channel real)."""
    if mask is None:
        return jnp.ones((batch, channels), jnp.bool_)
    return jnp.broadcast_to(jnp.asarray(mask), (batch, channels))


def _split(x: jax.Array, sizes: tuple[int, ...]) -> list[jax.Array]:
    bounds = [sum(sizes[:i]) for i in range(1, len(sizes))]
    return list(jnp.split(x, bounds, axis=1))


class ModalityLayer(nn.Module):
    """Layers 1-2: each stream runs its own block and attends only within itself."""

    config: PSRConfig

    @nn.compact
    def __call__(self, streams, masks, deterministic):
        return [
            StreamBlock(self.config, use_moe=False, name=name)(x, m, deterministic)[0]
            for name, x, m in zip(STREAMS, streams, masks, strict=True)
        ]


class FusionLayer(nn.Module):
    """Layers 3-5: per-stream blocks (MoE in visual/F/T), then the bottleneck exchange (Eq. (2))."""

    config: PSRConfig

    @nn.compact
    def __call__(self, streams, masks, bottleneck, deterministic):
        out, stats = [], {}
        for name, x, m in zip(STREAMS, streams, masks, strict=True):
            x, st = StreamBlock(self.config, use_moe=name in _MOE_STREAMS, name=name)(x, m, deterministic)
            out.append(x)
            if st is not None:
                stats[name] = st
        x_all = jnp.concatenate(out, axis=1)
        mask_all = jnp.concatenate(masks, axis=1)
        z, bottleneck = BottleneckExchange(self.config, name="exchange")(x_all, mask_all, bottleneck, deterministic)
        return z, bottleneck, stats


class PSREncoder(nn.Module):
    """Image tokens + sensorimotor history -> EncoderOutput(z [L, B, N, D], z_mask, route_loss, metrics)."""

    config: PSRConfig

    @nn.compact
    def __call__(
        self,
        image_tokens: Float[ArrayLike, "B N_cam T_img W_img"],
        image_masks: Bool[ArrayLike, "B N_cam"],
        ft_history: Float[ArrayLike, "B h C_ft"],
        joint_state_history: Float[ArrayLike, "B h A"],
        joint_effort_history: Float[ArrayLike, "B h C_eff"],
        history_mask: Bool[ArrayLike, "B h"],
        joint_mask: Bool[ArrayLike, "B A"] | Bool[ArrayLike, " A"],
        *,
        deterministic: bool = True,
        ft_mask: Bool[ArrayLike, "B C_ft"] | Bool[ArrayLike, " C_ft"] | None = None,
        effort_mask: Bool[ArrayLike, "B C_eff"] | Bool[ArrayLike, " C_eff"] | None = None,
    ) -> EncoderOutput:
        """Shapes are checked against the config (`check_encoder_inputs`) before anything is traced."""
        cfg, dt = self.config, self.config.compute_dtype
        check_encoder_inputs(
            cfg, image_tokens, image_masks, ft_history, joint_state_history, joint_effort_history,
            history_mask, joint_mask, ft_mask, effort_mask,
        )  # fmt: skip
        image_tokens, image_masks, ft_history, joint_state_history, joint_effort_history, history_mask = map(
            jnp.asarray, (image_tokens, image_masks, ft_history, joint_state_history, joint_effort_history, history_mask)
        )
        b = image_tokens.shape[0]
        joint_mask = jnp.broadcast_to(jnp.asarray(joint_mask), (b, cfg.action_dim))
        ft_mask = channel_mask(ft_mask, b, cfg.ft_channels)
        effort_mask = channel_mask(effort_mask, b, cfg.effort_channels)

        visual = VisualSlots(cfg, name="visual_slots")(image_tokens, image_masks)
        ft = FTTokens(cfg, name="ft_tokens")(ft_history, history_mask, ft_mask)
        proprio = ProprioTokens(cfg, name="proprio_tokens")(
            joint_state_history, joint_effort_history, history_mask, joint_mask, effort_mask
        )
        streams = list(SensorimotorEmbeddings(cfg, name="embeddings")(visual, ft, proprio))
        ft_tokens_mask = history_mask & jnp.any(ft_mask, axis=-1)[:, None]  # no F/T channel: no F/T stream
        masks = [jnp.ones((b, cfg.num_visual_slots), jnp.bool_), ft_tokens_mask, history_mask]
        z_mask = jnp.concatenate(masks, axis=1)

        zs: list[jax.Array] = []
        layer = 0
        for _ in range(cfg.num_modality_layers):
            layer += 1
            streams = ModalityLayer(cfg, name=f"layer_{layer}_modality")(streams, masks, deterministic)
            zs.append(jnp.concatenate(streams, axis=1))

        moe_stats: dict[str, MoEStats] = {}
        if cfg.num_fusion_layers:
            bottleneck = self.param(
                "bottleneck", nn.initializers.normal(0.02), (cfg.num_bottleneck, cfg.width), jnp.float32
            )
            bottleneck = jnp.broadcast_to(bottleneck.astype(dt)[None], (b, cfg.num_bottleneck, cfg.width))
        for _ in range(cfg.num_fusion_layers):
            layer += 1
            name = f"layer_{layer}_fusion"
            z, bottleneck, stats = FusionLayer(cfg, name=name)(streams, masks, bottleneck, deterministic)
            moe_stats.update({f"{name}/{stream}": st for stream, st in stats.items()})
            zs.append(z)
            streams = _split(z, cfg.stream_sizes)

        x = jnp.concatenate(streams, axis=1).astype(dt)
        for _ in range(cfg.num_refinement_layers):
            layer += 1
            x, _ = StreamBlock(cfg, use_moe=False, name=f"layer_{layer}_refinement")(x, z_mask, deterministic)
            zs.append(x)

        z = jnp.stack([zi.astype(dt) for zi in zs])
        route_losses = [st.route_loss for st in moe_stats.values()]
        route_loss = jnp.mean(jnp.stack(route_losses)) if route_losses else jnp.zeros((), jnp.float32)
        metrics = {"route_loss": route_loss}
        for key, st in moe_stats.items():
            metrics[f"moe/{key}/expert_load"] = st.expert_load
            metrics[f"moe/{key}/dropped_fraction"] = st.dropped_fraction
            metrics[f"moe/{key}/router_entropy"] = st.router_entropy
            metrics[f"moe/{key}/load_balance_loss"] = st.load_balance_loss
            metrics[f"moe/{key}/router_z_loss"] = st.router_z_loss
        return EncoderOutput(z=z, z_mask=z_mask, route_loss=route_loss.astype(jnp.float32), metrics=metrics)
