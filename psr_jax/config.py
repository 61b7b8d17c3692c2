"""PSR encoder / prediction decoder configuration: frozen dataclasses and the preset registry.

Every field says where its value comes from: "paper" (Sec. III or Implementation Details of
`psr-paper.tex`) or "our choice" (the paper leaves it open). The `paper` preset reproduces the paper's
shape; its open widths were chosen so that the PSR encoder has 1.17 B parameters excluding pi0.5
(`psr_jax.params.count_encoder_params(get_config("paper"))`), the decoder being counted separately.

    >>> from psr_jax.config import get_config
    >>> cfg = get_config("tiny")
    >>> cfg.num_tokens       # visual slots + F/T tokens + proprio tokens
    16
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Callable, Mapping
from typing import Any, Literal

import jax.numpy as jnp

from openpi_bridge.errors import ConfigError, lookup

DType = Literal["float32", "bfloat16"]
_DTYPES: Mapping[str, Any] = types.MappingProxyType({"float32": jnp.float32, "bfloat16": jnp.bfloat16})


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclasses.dataclass(frozen=True)
class MoEConfig:
    """The sparsely gated FFN of the visual and F/T streams in the fusion layers (Sec. III-C)."""

    num_experts: int = 4  # paper: "each comprising four experts"
    top_k: int = 2  # paper: Top-2 routing (GShard)
    # Our choice: expert capacity = ceil(capacity_factor * top_k * tokens_per_group / num_experts).
    # 1.25 is Switch Transformer's training default; tokens over capacity pass through the residual.
    capacity_factor: float = 1.25
    # Our choice: one routing group = the tokens of one stream of one example, so an example's
    # outputs never depend on what else is in the batch (and batch-1 serving equals batched eval).

    def __post_init__(self) -> None:
        _require(self.num_experts >= 1, f"moe.num_experts must be >= 1, got {self.num_experts}")
        _require(
            1 <= self.top_k <= self.num_experts,
            f"moe.top_k must be in [1, num_experts={self.num_experts}], got {self.top_k}",
        )
        _require(self.capacity_factor > 0, f"moe.capacity_factor must be > 0, got {self.capacity_factor}")


@dataclasses.dataclass(frozen=True)
class DecoderConfig:
    """The training-only prediction decoder (Sec. III-B): shared decoder, target queries, 3 heads."""

    width: int = 1024  # our choice (decoder is not part of the 1.17 B encoder count)
    num_layers: int = 2  # our choice: each = query self-attention, cross-attention to Z, FFN
    num_heads: int = 8  # our choice
    head_dim: int = 128  # our choice
    mlp_ratio: int = 4  # our choice: gated-GELU hidden = mlp_ratio * width
    # Our choice (off by default; the paper's targets are unchanged, only the heads' parameterization):
    # the F/T and effort heads predict the change from the last observed frame (added back in
    # `PSRVLA.stage1_loss`, `losses.add_last_observed`) and start at zero, so at init they equal the
    # persistence baseline; the displacement head predicts the (normalized) displacement as is.
    residual: bool = False
    # Our choice (off by default; needs `residual`): the residual F/T and effort heads also add a learned
    # linear filter of the history's changes from the last observed frame, one weight per (future step,
    # history frame) shared by the target's channels, zero at init (still exactly persistence then).
    # The weights are `history_filter_scale` x a parameter, so that Adam moves them at that multiple of
    # the learning rate (the optimal weights are O(0.1-0.3); the decoder's own rate would take ~1k steps).
    history_filter: bool = False
    history_filter_scale: float = 10.0

    def __post_init__(self) -> None:
        for name in ("width", "num_layers", "num_heads", "head_dim", "mlp_ratio"):
            _require(getattr(self, name) >= 1, f"decoder.{name} must be >= 1, got {getattr(self, name)}")
        _require(not self.history_filter or self.residual, "decoder.history_filter needs decoder.residual")
        _require(self.history_filter_scale > 0, f"decoder.history_filter_scale must be > 0, got "
                 f"{self.history_filter_scale}")


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """(alpha, beta, gamma, delta) of Eq. (1)."""

    alpha: float = 1.0  # paper: future F/T
    beta: float = 1.0  # paper: future joint effort
    gamma: float = 0.1  # paper: terminal joint-state displacement
    delta: float = 0.001  # paper: routing regularizer


@dataclasses.dataclass(frozen=True)
class PSRConfig:
    """Shapes of the inputs, of the PSR encoder, of the prediction decoder and the loss weights."""

    # ---- inputs (must agree with psr_jax/data/schema.py and with pi0.5) ----
    history: int = 12  # paper: h = 12 frames (0.4 s at 30 Hz)
    horizon: int = 30  # paper: p = k = 30 (1.0 s)
    ft_channels: int = 12  # paper: two 6-axis wrist F/T sensors
    effort_channels: int = 20  # paper: joint effort channels
    action_dim: int = 32  # pi0.5's action dimension; joint states are padded to it with a mask
    num_cameras: int = 3  # pi0.5: base_0_rgb, left_wrist_0_rgb, right_wrist_0_rgb
    image_tokens_per_camera: int = 256  # pi0.5: SigLIP So400m/14 on 224x224 -> 16x16 tokens
    image_token_width: int = 2048  # pi0.5: PaliGemma gemma_2b width (SigLIP tokens after its head)

    # ---- encoder (paper: 6 layers = 2 modality-independent + 3 fusion + 1 refinement) ----
    num_modality_layers: int = 2  # paper
    num_fusion_layers: int = 3  # paper
    num_refinement_layers: int = 1  # paper
    width: int = 1536  # our choice (sized for the paper's 1.17 B encoder parameters)
    num_heads: int = 12  # our choice
    head_dim: int = 128  # our choice
    mlp_ratio: int = 4  # our choice: every FFN / expert is gated GELU with hidden = mlp_ratio * width
    num_visual_slots: int = 64  # our choice: learned queries compressing 3 x 256 image tokens
    num_bottleneck: int = 8  # our choice: bottleneck tokens b_i of Eq. (2)
    # Our choice: one F/T token per history frame and one proprio token (joint state + effort) per
    # history frame, so a masked frame masks exactly its two tokens.
    sensor_frames_per_token: int = 1
    # Our choice: g_i = sigmoid(eta_i), one scalar eta per fusion layer, eta initialised to 0 (g = 0.5),
    # so the exchange is active from the first Stage-1 step (nothing pretrained needs preserving).
    fusion_gate_init: float = 0.0
    moe: MoEConfig = dataclasses.field(default_factory=MoEConfig)
    dropout: float = 0.0  # our choice: residual-branch dropout rate (off by default)
    norm_eps: float = 1e-6  # our choice: RMSNorm epsilon
    # Compute dtype of activations and matmuls; parameters stay float32 and the MoE router, softmaxes,
    # norms and losses always run in float32.
    dtype: DType = "float32"

    # ---- prediction decoder and loss ----
    decoder: DecoderConfig = dataclasses.field(default_factory=DecoderConfig)
    loss: LossWeights = dataclasses.field(default_factory=LossWeights)

    def __post_init__(self) -> None:
        positive = (
            "history", "horizon", "ft_channels", "effort_channels", "action_dim", "num_cameras",
            "image_tokens_per_camera", "image_token_width", "width", "num_heads", "head_dim", "mlp_ratio",
            "num_visual_slots", "num_bottleneck", "sensor_frames_per_token",
        )  # fmt: skip
        for name in positive:
            _require(getattr(self, name) >= 1, f"PSRConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("num_modality_layers", "num_fusion_layers", "num_refinement_layers"):
            _require(getattr(self, name) >= 0, f"PSRConfig.{name} must be >= 0, got {getattr(self, name)}")
        _require(self.num_layers >= 1, "PSRConfig needs at least one encoder layer")
        _require(
            self.sensor_frames_per_token == 1,
            f"PSRConfig.sensor_frames_per_token: only 1 (one token per frame) is implemented, "
            f"got {self.sensor_frames_per_token}",
        )
        _require(self.dtype in _DTYPES, f"PSRConfig.dtype must be one of {sorted(_DTYPES)}, got {self.dtype!r}")
        _require(0.0 <= self.dropout < 1.0, f"PSRConfig.dropout must be in [0, 1), got {self.dropout}")

    # ---- derived sizes ----
    @property
    def num_layers(self) -> int:
        """Encoder depth = number of z_i in Z."""
        return self.num_modality_layers + self.num_fusion_layers + self.num_refinement_layers

    @property
    def mlp_dim(self) -> int:
        return self.mlp_ratio * self.width

    @property
    def num_sensor_tokens(self) -> int:
        """Tokens per sensor stream (F/T, and likewise proprio)."""
        return math.ceil(self.history / self.sensor_frames_per_token)

    @property
    def num_tokens(self) -> int:
        """N: the token count of every z_i (visual slots + F/T tokens + proprio tokens)."""
        return self.num_visual_slots + 2 * self.num_sensor_tokens

    @property
    def stream_sizes(self) -> tuple[int, int, int]:
        """Token counts of the (visual, F/T, proprio) streams, in z's token order."""
        return (self.num_visual_slots, self.num_sensor_tokens, self.num_sensor_tokens)

    @property
    def compute_dtype(self) -> Any:
        return _DTYPES[self.dtype]

    def replace(self, **changes: Any) -> PSRConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PSRConfig:
        """Inverse of `to_dict`; unknown keys are an error naming them."""
        nested = {"moe": MoEConfig, "decoder": DecoderConfig, "loss": LossWeights}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"PSRConfig.from_dict: unknown keys {unknown}; known keys: {sorted(known)}")
        kwargs = dict(d)
        for key, sub in nested.items():
            if key in kwargs and isinstance(kwargs[key], Mapping):
                kwargs[key] = sub(**kwargs[key])
        return cls(**kwargs)


def _paper() -> PSRConfig:
    # All defaults are the paper's constants and our paper-sized open choices.
    return PSRConfig()


def _mid() -> PSRConfig:
    # A mid size for benchmarks on one host: paper constants, smaller open widths, PaliGemma-mid tokens.
    return PSRConfig(
        image_token_width=512,
        width=512,
        num_heads=8,
        head_dim=64,
        num_visual_slots=32,
        num_bottleneck=8,
        decoder=DecoderConfig(width=256, num_layers=2, num_heads=4, head_dim=64),
    )


def _tiny() -> PSRConfig:
    # CPU tests: seconds to compile. image_token_width 64 / 256 tokens per camera / action_dim 32
    # match the openpi fixture `openpi_pi05_tiny_a`; horizon 10 matches its action_horizon.
    return PSRConfig(
        history=6,
        horizon=10,
        image_token_width=64,
        width=32,
        num_heads=2,
        head_dim=16,
        mlp_ratio=2,
        num_visual_slots=4,
        num_bottleneck=2,
        decoder=DecoderConfig(width=32, num_layers=1, num_heads=2, head_dim=16, mlp_ratio=2),
    )


def _sim() -> PSRConfig:
    # The `sim` policy's encoder: the paper's 6 levels and constants (h = 12) at widths in proportion to
    # pi05_sim (image tokens 16 per camera, 64 wide; horizon 10): 0.32 M encoder parameters per M of pi0.5
    # (the paper's 1.17 B / 3.35 B = 0.35), fast enough for thousands of CPU steps.
    return PSRConfig(
        horizon=10,
        image_tokens_per_camera=16,
        image_token_width=64,
        width=32,
        num_heads=2,
        head_dim=16,
        mlp_ratio=2,
        num_visual_slots=8,
        num_bottleneck=4,
        decoder=DecoderConfig(width=32, num_layers=1, num_heads=2, head_dim=16, mlp_ratio=2),
    )


PRESETS: Mapping[str, Callable[[], PSRConfig]] = types.MappingProxyType(
    {"paper": _paper, "mid": _mid, "tiny": _tiny, "sim": _sim}
)
"""Named presets (read-only). `paper`: the paper's shape; `tiny`: CPU tests; `mid`: benchmarks; `sim`: the
CPU policy of the simulated suite (with pi05_sim)."""


def get_config(name: str, **overrides: Any) -> PSRConfig:
    """The preset `name`, with optional field overrides (`get_config("tiny", dtype="bfloat16")`)."""
    cfg = lookup(PRESETS, name, "PSR preset")()
    return cfg.replace(**overrides) if overrides else cfg
