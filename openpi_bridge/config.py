"""Configs for pi0.5 as openpi builds it: the Gemma mixture, SigLIP and the pi0.5 model around them.

All configs are frozen dataclasses. Named sizes come from two registries that mirror openpi's own
variant functions (`openpi.models.gemma.get_config`, `openpi.models.siglip.decode_variant`), and
whole-model presets live in `PRESETS` (`pi05_preset(name)`). A fixture written by openpi carries its
sizes in `meta.json`; `Pi05Config.from_fixture_meta` reads every dimension from there.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping, Sequence
from typing import Any

from openpi_bridge.errors import ConfigError

# The real PaliGemma vocabulary (openpi `gemma.PALIGEMMA_VOCAB_SIZE`).
PALIGEMMA_VOCAB_SIZE = 257_152
# openpi `model.IMAGE_KEYS`: the cameras pi0.5 expects, in the order their tokens enter the prefix.
IMAGE_KEYS: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
# openpi `model.IMAGE_RESOLUTION`: images are resized with padding to this (height, width).
IMAGE_RESOLUTION: tuple[int, int] = (224, 224)

_DTYPES = ("float32", "bfloat16", "float16")


def _unknown(kind: str, name: str, known: Sequence[str]) -> ConfigError:
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"Unknown {kind} {name!r}; known: {sorted(known)}.{hint}")


def _check_positive(owner: str, **fields: int) -> None:
    for name, value in fields.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{owner}.{name} must be a positive int, got {value!r}")


# --------------------------------------------------------------------------------------------------
# Gemma


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One token group ("expert") of the Gemma mixture."""

    width: int  # d_model of this group's residual stream
    depth: int  # number of layers (every group of a mixture has the same depth)
    mlp_dim: int  # hidden size of the gated-GELU MLP
    num_heads: int  # query heads
    num_kv_heads: int  # key/value heads (== num_heads: one fused qkv_einsum; fewer: grouped-query attention)
    head_dim: int  # per-head size of q, k, v

    def __post_init__(self):
        _check_positive(
            "GemmaConfig",
            width=self.width,
            depth=self.depth,
            mlp_dim=self.mlp_dim,
            num_heads=self.num_heads,
            num_kv_heads=self.num_kv_heads,
            head_dim=self.head_dim,
        )
        if self.num_heads % self.num_kv_heads:
            raise ConfigError(f"GemmaConfig.num_heads ({self.num_heads}) must be a multiple of num_kv_heads ({self.num_kv_heads})")
        if self.head_dim % 2:
            raise ConfigError(f"GemmaConfig.head_dim must be even for RoPE, got {self.head_dim}")


# openpi `gemma.get_config` (the `*_lora` variants differ only by LoRA adapters, which we do not build).
GEMMA_VARIANTS: Mapping[str, GemmaConfig] = {
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    "gemma_300m": GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
    "gemma_2b": GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
}


def gemma_variant(name: str) -> GemmaConfig:
    """openpi's named Gemma sizes."""
    if name not in GEMMA_VARIANTS:
        raise _unknown("Gemma variant", name, GEMMA_VARIANTS)
    return GEMMA_VARIANTS[name]


# --------------------------------------------------------------------------------------------------
# SigLIP

# big_vision `vit.decode_variant` tables (Table 2 of arXiv:2106.04560): name -> (width, depth, mlp_dim, heads).
SIGLIP_SIZES: Mapping[str, tuple[int, int, int, int]] = {
    "mu": (32, 1, 128, 2),
    "Ti": (192, 12, 768, 3),
    "S": (384, 12, 1536, 6),
    "M": (512, 12, 2048, 8),
    "B": (768, 12, 3072, 12),
    "L": (1024, 24, 4096, 16),
    "So400m": (1152, 27, 4304, 16),
    "H": (1280, 32, 5120, 16),
    "g": (1408, 40, 6144, 16),
    "g-opt": (1536, 40, 6144, 16),
    "G": (1664, 48, 8192, 16),
    "G-opt": (1536, 48, 8192, 16),
    "e": (1792, 56, 15360, 16),
}


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    """The SigLIP ViT image encoder as pi0.5 uses it: learned position embedding, no pooling, a head Dense.

    The head projects to the PaliGemma width; its size is not part of this config (pi0.5 passes it in).
    """

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    patch_size: tuple[int, int] = (14, 14)

    def __post_init__(self):
        _check_positive("SiglipConfig", width=self.width, depth=self.depth, mlp_dim=self.mlp_dim, num_heads=self.num_heads)
        patch = tuple(int(p) for p in self.patch_size)
        if len(patch) != 2 or min(patch) < 1:
            raise ConfigError(f"SiglipConfig.patch_size must be two positive ints, got {self.patch_size!r}")
        object.__setattr__(self, "patch_size", patch)
        if self.width % self.num_heads:
            raise ConfigError(f"SiglipConfig.width ({self.width}) must be a multiple of num_heads ({self.num_heads})")

    @classmethod
    def from_variant(cls, variant: str, **overrides: Any) -> SiglipConfig:
        """Decode a big_vision name such as "So400m/14" or "B/16", then apply explicit field overrides."""
        name, _, patch = variant.partition("/")
        if name not in SIGLIP_SIZES:
            raise _unknown("SigLIP variant", name, SIGLIP_SIZES)
        width, depth, mlp_dim, num_heads = SIGLIP_SIZES[name]
        fields: dict[str, Any] = {"width": width, "depth": depth, "mlp_dim": mlp_dim, "num_heads": num_heads}
        if patch:
            fields["patch_size"] = (int(patch), int(patch))
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ConfigError(f"SiglipConfig overrides {sorted(unknown)} are not fields of SiglipConfig")
        fields.update(overrides)
        return cls(**fields)

    def num_patches(self, resolution: tuple[int, int]) -> int:
        """Image tokens per camera at `resolution` (height, width)."""
        (h, w), (ph, pw) = resolution, self.patch_size
        return (h // ph) * (w // pw)


# --------------------------------------------------------------------------------------------------
# pi0.5


@dataclasses.dataclass(frozen=True)
class Pi05Config:
    """pi0.5 (openpi `Pi0Config(pi05=True)`): PaliGemma + action expert + SigLIP + flow-matching heads."""

    paligemma: GemmaConfig = dataclasses.field(default_factory=lambda: gemma_variant("gemma_2b"))
    action_expert: GemmaConfig = dataclasses.field(default_factory=lambda: gemma_variant("gemma_300m"))
    siglip: SiglipConfig = dataclasses.field(default_factory=lambda: SiglipConfig.from_variant("So400m/14"))
    action_dim: int = 32  # actions and state are padded to this many channels
    action_horizon: int = 50  # action chunk length H = number of suffix tokens
    max_token_len: int = 200  # tokenized prompt length L (openpi's pi0.5 default)
    vocab_size: int = PALIGEMMA_VOCAB_SIZE  # rows of the token embedding
    dtype: str = "bfloat16"  # activation dtype (openpi `Pi0Config.dtype`); parameters are not cast by it
    param_dtype: str = "float32"  # dtype parameters are created in / cast to when loaded
    image_keys: tuple[str, ...] = IMAGE_KEYS  # cameras, in prefix order
    image_resolution: tuple[int, int] = IMAGE_RESOLUTION  # (height, width) the SigLIP sees
    # Scale of the train-time crop/rotation of non-wrist cameras (`observation.augment_image`): 1 is
    # openpi's (a 95% crop resized back, rotation in +-5 deg), s crops (1 - 0.05 s) and rotates +-5 s deg,
    # 0 turns both off (colour jitter stays). At 64 px a scale of 1 moves the target by pixels, i.e. by
    # centimetres on the head camera, far beyond a 5 mm insertion tolerance (see `_pi05_sim`).
    augment_geometry: float = 1.0

    def __post_init__(self):
        _check_positive(
            "Pi05Config",
            action_dim=self.action_dim,
            action_horizon=self.action_horizon,
            max_token_len=self.max_token_len,
            vocab_size=self.vocab_size,
        )
        for name in ("dtype", "param_dtype"):
            if getattr(self, name) not in _DTYPES:
                raise _unknown(f"Pi05Config.{name}", str(getattr(self, name)), _DTYPES)
        pg, ae = self.paligemma, self.action_expert
        # One attention runs over both token groups, so they must agree on its geometry (openpi asserts it).
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(pg, field) != getattr(ae, field):
                raise ConfigError(
                    f"paligemma.{field} ({getattr(pg, field)}) != action_expert.{field} ({getattr(ae, field)}): "
                    "the two token groups share one attention per layer"
                )
        object.__setattr__(self, "image_keys", tuple(self.image_keys))
        object.__setattr__(self, "image_resolution", tuple(int(x) for x in self.image_resolution))
        if not self.image_keys or len(set(self.image_keys)) != len(self.image_keys):
            raise ConfigError(f"Pi05Config.image_keys must be non-empty and unique, got {self.image_keys}")
        if not 0.0 <= self.augment_geometry <= 1.0:
            raise ConfigError(f"Pi05Config.augment_geometry must be in [0, 1], got {self.augment_geometry}")
        if any(r < p for r, p in zip(self.image_resolution, self.siglip.patch_size, strict=True)):
            raise ConfigError(f"image_resolution {self.image_resolution} is smaller than the patch {self.siglip.patch_size}")

    @property
    def num_image_tokens(self) -> int:
        """SigLIP tokens per camera."""
        return self.siglip.num_patches(self.image_resolution)

    @property
    def prefix_len(self) -> int:
        """Prefix tokens: every camera's image tokens, then the prompt."""
        return len(self.image_keys) * self.num_image_tokens + self.max_token_len

    def replace(self, **changes: Any) -> Pi05Config:
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_fixture_meta(cls, meta: Mapping[str, Any]) -> Pi05Config:
        """Build the config an openpi fixture was written with, from its parsed `meta.json`.

        Reads `config` (the pi0 config, both Gemma sizes, the SigLIP override, the vocabulary size),
        `image_key_order`, and the image resolution from `npz_keys["obs/images/<camera>"]`.
        """
        try:
            cfg = meta["config"]
            pi0 = cfg["pi0_config"]
            if not pi0.get("pi05", False):
                raise ConfigError("meta.json config.pi0_config.pi05 is not true: this fixture is not pi0.5")
            siglip = SiglipConfig(**cfg["siglip_decode_variant_override"])
            image_keys = tuple(meta["image_key_order"])
            shapes = {tuple(meta["npz_keys"][f"obs/images/{k}"]["shape"][1:3]) for k in image_keys}
            if len(shapes) != 1:
                raise ConfigError(f"cameras have different image sizes in npz_keys: {sorted(shapes)}")
            resolution = _model_resolution(shapes.pop(), siglip, cfg.get("num_image_tokens_per_camera"))
            return cls(
                paligemma=GemmaConfig(**cfg["paligemma"]),
                action_expert=GemmaConfig(**cfg["action_expert"]),
                siglip=siglip,
                action_dim=int(pi0["action_dim"]),
                action_horizon=int(pi0["action_horizon"]),
                max_token_len=int(pi0["max_token_len"]),
                vocab_size=int(cfg["vocab_size"]),
                dtype=str(pi0.get("dtype", "float32")),
                image_keys=image_keys,
                image_resolution=resolution,
            )
        except KeyError as err:
            raise ConfigError(f"fixture meta.json lacks key {err}; cannot build the model config") from err
        except TypeError as err:  # a config section with unknown or missing fields
            raise ConfigError(f"fixture meta.json: {err}; cannot build the model config") from err


def _model_resolution(input_hw: tuple[int, int], siglip: SiglipConfig, tokens: int | None) -> tuple[int, int]:
    """The resolution the fixture's SigLIP ran at: its input size, unless the recorded token count says
    the images were resized to openpi's fixed IMAGE_RESOLUTION first (as openpi's preprocessing does)."""
    input_hw = (int(input_hw[0]), int(input_hw[1]))
    if tokens is None:
        return input_hw
    for candidate in (input_hw, IMAGE_RESOLUTION):
        if siglip.num_patches(candidate) == int(tokens):
            return candidate
    raise ConfigError(
        f"num_image_tokens_per_camera = {tokens} fits neither the images' {input_hw} nor {IMAGE_RESOLUTION} "
        f"with patch {siglip.patch_size}"
    )


def _pi05_base() -> Pi05Config:
    return Pi05Config(
        paligemma=gemma_variant("gemma_2b"),
        action_expert=gemma_variant("gemma_300m"),
        siglip=SiglipConfig.from_variant("So400m/14"),
        action_dim=32,
        action_horizon=50,
        max_token_len=200,
    )


def _pi05_dummy() -> Pi05Config:
    # openpi's "dummy" Gemma in both groups and the smallest ViT: a debug-sized pi0.5.
    return Pi05Config(
        paligemma=gemma_variant("dummy"),
        action_expert=gemma_variant("dummy"),
        siglip=SiglipConfig.from_variant("mu/14"),
        action_dim=32,
        action_horizon=10,
        max_token_len=48,
        vocab_size=1024,
        dtype="float32",
    )


def _pi05_mid() -> Pi05Config:
    # The benchmark's mid size (issue 2 item 7); openpi took 0.586 s / 1.997 s per sample / train step on a
    # quiet 2-core CPU (quoted from STACK.md).
    return Pi05Config(
        paligemma=GemmaConfig(width=512, depth=6, mlp_dim=2048, num_heads=8, num_kv_heads=1, head_dim=64),
        action_expert=GemmaConfig(width=256, depth=6, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=64),
        siglip=SiglipConfig(width=256, depth=4, mlp_dim=1024, num_heads=4, patch_size=(14, 14)),
        action_dim=32,
        action_horizon=10,
        max_token_len=48,
        vocab_size=1024,
        dtype="float32",
    )


def _pi05_sim() -> Pi05Config:
    # The simulated suite's policy for 2 CPU cores (issue 17), randomly initialized (no checkpoint): SigLIP
    # at the dataset's native 64 px with 16 px patches, i.e. 16 tokens per camera and no resize to 224
    # (openpi's 256 tokens per camera would be 90% of the step on upsampled pixels); a Gemma mixture of
    # openpi's structure 4 layers deep (the action expert has one layer per PSR level, Eq. (3)), prompts of
    # up to 40 tokens (the sim's are ~30: task, 14 joint-state bins). Sizes were chosen on measured step and
    # compile times (bench/train.py), not on task success.
    # The head camera's crop/rotation is off: at 64 px openpi's (95% crop, +-5 deg) moves a target by 1.7 px
    # RMS at the image centre and 2.9 px RMS near a corner (max 5.1 px), i.e. 22-38 mm RMS at ~13 mm per
    # pixel, against a ~5 mm socket tolerance; scaled to 0.2 it is still 0.4-0.7 px (5-9 mm) RMS
    # (tests/test_sim_preset.py measures it). Colour jitter stays.
    return Pi05Config(
        paligemma=GemmaConfig(width=64, depth=4, mlp_dim=192, num_heads=4, num_kv_heads=1, head_dim=16),
        action_expert=GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=4, num_kv_heads=1, head_dim=16),
        siglip=SiglipConfig(width=64, depth=2, mlp_dim=128, num_heads=2, patch_size=(16, 16)),
        action_dim=32,
        action_horizon=10,
        max_token_len=40,
        vocab_size=1024,
        dtype="float32",
        image_resolution=(64, 64),
        augment_geometry=0.0,
    )


PRESETS = {"pi05_base": _pi05_base, "pi05_dummy": _pi05_dummy, "pi05_mid": _pi05_mid, "pi05_sim": _pi05_sim}


def pi05_preset(name: str) -> Pi05Config:
    """A named whole-model config (`pi05_base` is the released pi0.5)."""
    if name not in PRESETS:
        raise _unknown("pi0.5 preset", name, PRESETS)
    return PRESETS[name]()
