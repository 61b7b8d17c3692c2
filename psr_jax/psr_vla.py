"""PSR-VLA: pi0.5 whose action expert is augmented at several depths by the PSR hierarchy Z (Sec. III-D).

    obs ──► SigLIP ──► image tokens ──► prefix (+ prompt) ─────────────► PaliGemma ┐ shared attention
                            │                                                       │ per layer
    sensor history ─────────┴──► PSR encoder ──► Z = [z_1..z_6] ──► K/V per site ──► action expert
                                                   │                 (Eq. (3) after layers d_j)
                                                   └──► prediction decoder (Stage 1 only, Eq. (1))

Three entry points, all pure functions of a parameter tree (see `partition.py` for its layout):
  * `stage1_loss`   Eq. (1) with pi0.5 frozen: pi0.5 only supplies image tokens, under stop_gradient.
  * `stage2_loss`   pi0.5's flow-matching loss through the augmented action expert; no decoder.
  * `sample_actions` Euler flow with the prefix KV cache; Z and every site's K/V are computed once per
                    call, before the flow loop, and reused by every step (Sec. III-D).
`stage2_loss`, `velocity` and the flow loop are `conditioned_pi05.ConditionedPi05`'s, shared with the
baselines of `psr_jax.methods`; PSR-VLA supplies its parameters and hooks (`init_psr`, `pi05_hooks`).

The PSR encoder is traced inside a nested `jax.jit` named `psr_encoder`, so a traced program shows each
encoder evaluation as one call site (the tests count them).
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float

from openpi_bridge.batched_random import batched_init
from openpi_bridge.config import Pi05Config, pi05_preset
from openpi_bridge.errors import ConfigError, lookup
from openpi_bridge.gemma import ScannedHook
from openpi_bridge.observation import Observation, preprocess_observation, validate_observation
from openpi_bridge.pi05 import Prefix
from psr_jax import partition
from psr_jax.checks import check_array
from psr_jax.conditioned_pi05 import ConditionedPi05
from psr_jax.config import PSRConfig, get_config
from psr_jax.decoder import PredictionDecoder, Predictions
from psr_jax.encoder import EncoderOutput, PSREncoder
from psr_jax.injection import InjectionBlocks, InjectionCache, InjectionConfig, injection_sites
from psr_jax.losses import add_last_observed, check_targets
from psr_jax.losses import stage1_loss as prediction_loss

Params = dict[str, Any]

# Training-time randomness (`train=True`), each from its own key derived from the step key `rng`:
#   image augmentation  jax.random.split(rng, 3)[0], openpi's preprocess key (its compute_loss draws noise
#                       and time from the other two; Stage 1 draws neither, and uses the same position)
#   dropout             jax.random.fold_in(rng, DROPOUT_STREAM), for the PSR encoder and decoder where
#                       PSRConfig.dropout > 0
# Evaluation (train=False) and sampling draw nothing of either: the same inputs give the same outputs.
DROPOUT_STREAM = 0x64726F70  # "drop"


def augmentation_key(rng: jax.Array) -> jax.Array:
    return jax.random.split(rng, 3)[0]


def dropout_key(rng: jax.Array) -> jax.Array:
    return jax.random.fold_in(rng, DROPOUT_STREAM)


@dataclasses.dataclass(frozen=True)
class PSRVLAConfig:
    """pi0.5 + PSR encoder/decoder + injection, with the cross-part shape rules checked once here."""

    pi05: Pi05Config
    psr: PSRConfig
    injection: InjectionConfig = dataclasses.field(default_factory=InjectionConfig)

    def __post_init__(self):
        p, s = self.pi05, self.psr
        rules = {
            "psr.action_dim == pi05.action_dim": (s.action_dim, p.action_dim),
            "psr.image_token_width == pi05.paligemma.width": (s.image_token_width, p.paligemma.width),
            "psr.num_cameras == len(pi05.image_keys)": (s.num_cameras, len(p.image_keys)),
            "psr.image_tokens_per_camera == pi05.num_image_tokens": (s.image_tokens_per_camera, p.num_image_tokens),
        }
        for rule, (a, b) in rules.items():
            if a != b:
                raise ConfigError(f"PSRVLAConfig: {rule} violated ({a} != {b})")
        # Validates the alignment against the expert depth now rather than at first trace.
        injection_sites(self.injection.alignment, p.action_expert.depth, s.num_layers)

    def replace(self, **changes: Any) -> PSRVLAConfig:
        return dataclasses.replace(self, **changes)


def _paper() -> PSRVLAConfig:
    # The paper: pi0.5 base (18-layer expert), k = p = 30, the 1.17 B-parameter PSR encoder.
    psr = get_config("paper")
    return PSRVLAConfig(pi05=pi05_preset("pi05_base").replace(action_horizon=psr.horizon), psr=psr)


def _mid() -> PSRVLAConfig:
    # pi05_mid (35.7 M) with a PSR encoder in the paper's proportion to its pi0.5 (1.17 B / 3.35 B = 0.35):
    # width 160, 4 x 40 heads -> 12.9 M encoder parameters (0.36 x pi05_mid). The PSR `mid` preset on its
    # own (131 M, 3.7 x pi05_mid) is an encoder benchmark size, not a policy proportion.
    pi05 = pi05_preset("pi05_mid")
    psr = get_config(
        "mid",
        horizon=pi05.action_horizon,
        image_token_width=pi05.paligemma.width,
        width=160,
        num_heads=4,
        head_dim=40,
    )
    return PSRVLAConfig(pi05=pi05, psr=psr, injection=InjectionConfig(num_heads=4, head_dim=64))


def _dummy() -> PSRVLAConfig:
    # openpi's debug-sized pi0.5 has a 4-layer action expert, so this debug encoder has 4 levels
    # (1 modality-independent + 2 fusion + 1 refinement) to give one z per expert layer.
    pi05 = pi05_preset("pi05_dummy")
    psr = get_config(
        "tiny",
        horizon=pi05.action_horizon,
        image_token_width=pi05.paligemma.width,
        image_tokens_per_camera=pi05.num_image_tokens,
        num_modality_layers=1,
        num_fusion_layers=2,
        num_refinement_layers=1,
    )
    return PSRVLAConfig(pi05=pi05, psr=psr, injection=InjectionConfig(num_heads=2, head_dim=16))


def _sim() -> PSRVLAConfig:
    # pi05_sim (4-layer expert, 64 px, 16 tokens per camera) with the PSR `sim` encoder at 4 levels
    # (`levels_for_expert_depth`: 1 modality-independent, 2 fusion, 1 refinement; one injection after every
    # expert layer); 2 x 32 cross-attention heads (expert width 64).
    pi05 = pi05_preset("pi05_sim")
    psr = get_config("sim", horizon=pi05.action_horizon, image_token_width=pi05.paligemma.width,
                     image_tokens_per_camera=pi05.num_image_tokens, **levels_for_expert_depth(pi05.action_expert.depth))
    return PSRVLAConfig(pi05=pi05, psr=psr, injection=InjectionConfig(num_heads=2, head_dim=32))


PRESETS: Mapping[str, Callable[[], PSRVLAConfig]] = {"paper": _paper, "mid": _mid, "dummy": _dummy, "sim": _sim}


def vla_preset(name: str) -> PSRVLAConfig:
    return lookup(PRESETS, name, "PSR-VLA preset")()


def levels_for_expert_depth(expert_depth: int, levels: int = 6) -> dict[str, int]:
    """Our rule for an action expert shallower than the PSR hierarchy: fewer PSR levels.

    Every alignment but `output_level` needs one expert layer per level, so the encoder gets
    L = min(levels, depth) levels, the same for every alignment (ablations then compare one encoder).
    The layers are dropped keeping the paper's order (modality-independent, fusion, refinement) and at
    least one fusion layer, the paper's core: fusion = clip(L - 2, 1, 3); of the rest, one refinement
    layer once two remain, the others modality-independent. Depth 1: (0, 1, 0); 2: (1, 1, 0);
    3: (1, 1, 1); 4: (1, 2, 1) (openpi's `dummy` expert); 5: (1, 3, 1); >= 6: the paper's (2, 3, 1).
    """
    if expert_depth < 1:
        raise ValueError(f"action-expert depth must be >= 1, got {expert_depth}")
    n = min(levels, expert_depth)
    if n >= 6:
        return {"num_modality_layers": n - 4, "num_fusion_layers": 3, "num_refinement_layers": 1}
    fusion = min(3, max(1, n - 2))
    rest = n - fusion
    refinement = 1 if rest >= 2 else 0
    return {"num_modality_layers": rest - refinement, "num_fusion_layers": fusion, "num_refinement_layers": refinement}


def tiny_config_for(pi05: Pi05Config, **injection: Any) -> PSRVLAConfig:
    """The `tiny` PSR preset fitted to a given (e.g. fixture-built) pi0.5 config; an action expert with
    fewer than 6 layers gets fewer PSR levels (`levels_for_expert_depth`), for every alignment."""
    psr = get_config(
        "tiny",
        horizon=pi05.action_horizon,
        action_dim=pi05.action_dim,
        num_cameras=len(pi05.image_keys),
        image_token_width=pi05.paligemma.width,
        image_tokens_per_camera=pi05.num_image_tokens,
        **levels_for_expert_depth(pi05.action_expert.depth),
    )
    return PSRVLAConfig(pi05=pi05, psr=psr, injection=InjectionConfig(**{"num_heads": 2, "head_dim": 16, **injection}))


# -------------------------------------------------------------------------------------------------
# JSON form of a config (a saved policy's `policy.json` holds it)

_CONFIG_PARTS: Mapping[str, type] = {"pi05": Pi05Config, "psr": PSRConfig, "injection": InjectionConfig}


def _jsonable(x: Any, where: str) -> Any:
    """Tuples become lists; every leaf must be a JSON scalar (a config holds nothing else)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in x.items()}
    if isinstance(x, (tuple, list)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(x)]
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise TypeError(f"config_to_dict: {where} is a {type(x).__name__}, which has no JSON form")


def config_to_dict(cfg: PSRVLAConfig) -> dict[str, Any]:
    """{"pi05": ..., "psr": ..., "injection": ...} of plain JSON values; `config_from_dict` inverts it."""
    parts = {"pi05": dataclasses.asdict(cfg.pi05), "psr": cfg.psr.to_dict(), "injection": dataclasses.asdict(cfg.injection)}
    return _jsonable(parts, "config")


def _check_keys(cls: type, d: Any, where: str) -> None:
    """Unknown keys anywhere in the nested dict of dataclass `cls` are an error naming them."""
    if not isinstance(d, Mapping):
        raise TypeError(f"config_from_dict: {where} must be a mapping for {cls.__name__}, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(d) - set(hints))
    if unknown:
        raise ConfigError(f"config_from_dict: {where} has unknown keys {unknown}; {cls.__name__} has {sorted(hints)}")
    for name, value in d.items():
        if dataclasses.is_dataclass(hints[name]):
            _check_keys(hints[name], value, f"{where}.{name}")


def _build(cls: type, d: Mapping[str, Any]) -> Any:
    """`cls(**d)` with nested dataclasses built and JSON lists turned back into the declared tuples."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in d.items():
        if dataclasses.is_dataclass(hints[name]):
            value = _build(hints[name], value)
        elif typing.get_origin(hints[name]) is tuple:
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def config_from_dict(d: Mapping[str, Any]) -> PSRVLAConfig:
    """Inverse of `config_to_dict`; unknown keys (at any depth) are an error naming them."""
    _check_keys(PSRVLAConfig, d, "config")
    missing = sorted(set(_CONFIG_PARTS) - set(d) - {"injection"})  # injection has a default, pi05/psr do not
    if missing:
        raise ConfigError(f"config_from_dict: config lacks {missing}; has {sorted(d)}")
    return PSRVLAConfig(
        pi05=_build(Pi05Config, d["pi05"]),
        psr=PSRConfig.from_dict(d["psr"]),
        injection=_build(InjectionConfig, d.get("injection", {})),
    )


# -------------------------------------------------------------------------------------------------
# Inputs


@struct.dataclass
class SensorHistory:
    """The sensorimotor history H_t of Sec. III-A, normalized, with masks (schema.py's history keys)."""

    ft_history: Float[Array, "B h C_ft"]
    joint_state_history: Float[Array, "B h A"]
    joint_effort_history: Float[Array, "B h C_eff"]
    history_mask: Bool[Array, "B h"]
    joint_mask: Bool[Array, "B A"]
    # Channel masks (schema.py): True on real F/T / effort channels; None = every channel real.
    ft_mask: Bool[Array, "B C_ft"] | None = None
    effort_mask: Bool[Array, "B C_eff"] | None = None

    @classmethod
    def from_batch(cls, batch: Mapping[str, Any]) -> SensorHistory:
        missing = [k for k in ("ft_history", "joint_state_history", "joint_effort_history", "history_mask", "joint_mask") if k not in batch]
        if missing:
            raise ConfigError(f"batch lacks sensor keys {missing}; has {sorted(batch)}")
        jm = batch["joint_mask"]
        b = batch["ft_history"].shape[0]
        if getattr(jm, "ndim", 0) == 1:
            jm = jnp.broadcast_to(jm, (b, jm.shape[0]))
        return cls(
            ft_history=batch["ft_history"],
            joint_state_history=batch["joint_state_history"],
            joint_effort_history=batch["joint_effort_history"],
            history_mask=batch["history_mask"],
            joint_mask=jm,
            **{k: _batched(batch[k], b) for k in ("ft_mask", "effort_mask") if batch.get(k) is not None},
        )


def _batched(mask: Any, b: int) -> Any:
    return jnp.broadcast_to(mask, (b, mask.shape[0])) if getattr(mask, "ndim", 0) == 1 else mask


def validate_sensors(sensors: SensorHistory, config: PSRConfig, batch_size: int) -> None:
    """Shapes/dtypes of every sensor field, and (on concrete arrays) no NaN/Inf; errors name the field."""
    if not isinstance(sensors, SensorHistory):
        raise TypeError(f"expected a SensorHistory, got {type(sensors).__name__}")
    c, b = config, batch_size
    check_array("ft_history", sensors.ft_history, {"B": b, "h": c.history, "C_ft": c.ft_channels}, "float")
    check_array("joint_state_history", sensors.joint_state_history, {"B": b, "h": c.history, "A": c.action_dim}, "float")
    check_array("joint_effort_history", sensors.joint_effort_history, {"B": b, "h": c.history, "C_eff": c.effort_channels}, "float")
    check_array("history_mask", sensors.history_mask, {"B": b, "h": c.history}, "bool")
    check_array("joint_mask", sensors.joint_mask, {"B": b, "A": c.action_dim}, "bool")
    if sensors.ft_mask is not None:
        check_array("ft_mask", sensors.ft_mask, {"B": b, "C_ft": c.ft_channels}, "bool")
    if sensors.effort_mask is not None:
        check_array("effort_mask", sensors.effort_mask, {"B": b, "C_eff": c.effort_channels}, "bool")
    for name in ("ft_history", "joint_state_history", "joint_effort_history"):
        x = getattr(sensors, name)
        if isinstance(x, jax.core.Tracer):
            continue  # values are checked where they are concrete (before jit)
        finite = np.isfinite(np.asarray(x, np.float32))
        if not finite.all():
            idx = tuple(int(i) for i in np.argwhere(~finite)[0])
            raise ValueError(f"{name}: non-finite value {np.asarray(x)[idx]} at index {idx} (batch, frame, channel)")


def validate_method_inputs(pi05: Pi05Config, sensors_spec: Any, obs: Observation, sensors: Any) -> None:
    """Any method's inputs, checked before tracing (contract 5): the observation always; the sensor history
    (shapes, dtypes, finiteness) when the method reads one (`sensors_spec`: a `PSRConfig` or a
    `methods.SensorSpec`; None: no sensor input)."""
    validate_observation(obs, pi05)
    if sensors_spec is not None:
        validate_sensors(sensors, sensors_spec, obs.batch_size)


def validate_inputs(config: PSRVLAConfig, obs: Observation, sensors: SensorHistory) -> None:
    """Everything PSR-VLA reads, checked before tracing (contract 5)."""
    validate_method_inputs(config.pi05, config.psr, obs, sensors)


# -------------------------------------------------------------------------------------------------
# The model


@dataclasses.dataclass(frozen=True)
class PSRVLA(ConditionedPi05):
    """Stage 2 and sampling (`ConditionedPi05`) condition pi0.5 through Eq. (3) at `sites`; the prediction
    decoder is not called there. The encoder's routing loss is Stage 1's only: Stage 2's objective is flow
    matching alone, and its diagnostics carry the encoder MoE's routing metrics `moe/<layer>/<stream>/...`
    as Stage 1 reports them. `stage2_loss(train=True)` applies the encoder's dropout from `dropout_key(rng)`
    where the config has dropout > 0."""

    config: PSRVLAConfig
    remat: bool = True

    @functools.cached_property
    def encoder(self) -> PSREncoder:
        return PSREncoder(self.config.psr)

    @functools.cached_property
    def decoder(self) -> PredictionDecoder:
        return PredictionDecoder(self.config.psr)

    @functools.cached_property
    def sites(self):
        return injection_sites(self.config.injection.alignment, self.config.pi05.action_expert.depth, self.config.psr.num_layers)

    @functools.cached_property
    def injection(self) -> InjectionBlocks:
        c = self.config
        return InjectionBlocks(
            c.injection,
            self.sites,
            expert_width=c.pi05.action_expert.width,
            z_width=c.psr.width,
            dtype=jnp.dtype(c.pi05.dtype),
        )

    # ---- parameters ----

    def _example_inputs(self, batch: int = 1):
        c, p = self.config.psr, self.config.pi05
        image_tokens = jnp.zeros((batch, c.num_cameras, c.image_tokens_per_camera, c.image_token_width), jnp.float32)
        sensors = SensorHistory(
            ft_history=jnp.zeros((batch, c.history, c.ft_channels), jnp.float32),
            joint_state_history=jnp.zeros((batch, c.history, c.action_dim), jnp.float32),
            joint_effort_history=jnp.zeros((batch, c.history, c.effort_channels), jnp.float32),
            history_mask=jnp.ones((batch, c.history), jnp.bool_),
            joint_mask=jnp.ones((batch, c.action_dim), jnp.bool_),
        )
        z = jnp.zeros((c.num_layers, batch, c.num_tokens, c.width), jnp.float32)
        z_mask = jnp.ones((batch, c.num_tokens), jnp.bool_)
        h = jnp.zeros((batch, p.action_horizon, p.action_expert.width), jnp.float32)
        return image_tokens, jnp.ones((batch, c.num_cameras), jnp.bool_), sensors, z, z_mask, h

    @batched_init
    def init_psr(self, rng: jax.Array) -> Params:
        """Fresh PSR parameters: encoder, injection (zero output projections), decoder."""
        k_enc, k_inj, k_dec = jax.random.split(rng, 3)
        tokens, masks, s, z, z_mask, h = self._example_inputs()
        enc = self.encoder.init(
            k_enc, tokens, masks, s.ft_history, s.joint_state_history, s.joint_effort_history, s.history_mask, s.joint_mask
        )["params"]
        inj = self.injection.init(k_inj, z, z_mask, h)["params"]
        dec = self.decoder.init(k_dec, z, z_mask, history=(s.ft_history, s.joint_effort_history, s.history_mask))["params"]
        return {"psr_encoder": enc, "psr_injection": inj, "psr_decoder": dec}

    def init_extra(self, rng: jax.Array) -> Params:
        return self.init_psr(rng)

    # ---- the PSR encoder and the hook into the action expert ----

    def encode(
        self,
        params: Params,
        image_tokens: Float[Array, "B C N W"],
        image_masks: Bool[Array, "B C"],
        sensors: SensorHistory,
        *,
        deterministic: bool = True,
        dropout_rng: jax.Array | None = None,
    ) -> EncoderOutput:
        """Z = PSR encoder(image tokens of the pi0.5 prefix, sensor history); `deterministic=False` applies
        the config's dropout with `dropout_rng`."""
        encoder = self.encoder
        if not deterministic and dropout_rng is None:
            raise ValueError("encode(deterministic=False) needs a dropout_rng")

        def psr_encoder(enc_params, tokens, masks, sensors, dropout_rng):
            return encoder.apply(
                {"params": enc_params},
                tokens.astype(jnp.float32),
                masks,
                sensors.ft_history,
                sensors.joint_state_history,
                sensors.joint_effort_history,
                sensors.history_mask,
                sensors.joint_mask,
                deterministic=deterministic,
                ft_mask=sensors.ft_mask,
                effort_mask=sensors.effort_mask,
                rngs=None if dropout_rng is None else {"dropout": dropout_rng},
            )

        return jax.jit(psr_encoder)(params["psr_encoder"], image_tokens, image_masks, sensors, dropout_rng)

    def injection_cache(self, params: Params, encoded: EncoderOutput) -> InjectionCache:
        return self.injection.apply({"params": params["psr_injection"]}, encoded.z, encoded.z_mask, method="precompute")

    def hook_from_cache(self, params: Params, cache: InjectionCache):
        inj_params = {"params": params["psr_injection"]}

        def expert_hook(j: int | jax.Array, h: jax.Array) -> jax.Array:
            return self.injection.apply(inj_params, j, h, cache, method="apply_site")

        # apply_site indexes the stacked per-site arrays, so j may be traced: the action expert then stays
        # one scan over all its layers with Eq. (3) inside the body (compiled once, not once per site).
        return ScannedHook(expert_hook)

    def hook_factory(self, params: Params, sensors: SensorHistory, *, dropout_rng: jax.Array | None = None,
                     sink: dict[str, Any] | None = None):
        """prefix -> expert hook. Z and the per-site K/V are computed when the factory is called
        (once per pi0.5 call: once per `sample_actions`, before its flow loop). With `dropout_rng` the
        encoder runs with the config's dropout (training only). With `sink` (a dict), the encoder's
        routing diagnostics `moe/...` are put there when the factory runs (in the caller's trace)."""

        def factory(prefix: Prefix):
            encoded = self.encode(params, prefix.image_tokens, prefix.image_masks, sensors,
                                  deterministic=dropout_rng is None, dropout_rng=dropout_rng)
            if sink is not None:
                sink.update({k: v for k, v in encoded.metrics.items() if k != "route_loss"})
            return self.hook_from_cache(params, self.injection_cache(params, encoded))

        return factory

    def pi05_hooks(self, params: Params, sensors: SensorHistory, *, rng: jax.Array | None = None,
                   sink: dict[str, Any] | None = None) -> dict[str, Any]:
        """Eq. (3) at the injection sites; with the step key `rng` (training) the encoder's dropout."""
        return {"hook_factory": self.hook_factory(params, sensors, dropout_rng=None if rng is None else dropout_key(rng),
                                                  sink=sink),
                "hook_layers": self.sites.layers}

    def _validate(self, obs: Observation, sensors: SensorHistory) -> None:
        validate_inputs(self.config, obs, sensors)

    # ---- Stage 1 ----

    def stage1_loss(
        self,
        params: Params,
        obs: Observation,
        sensors: SensorHistory,
        targets: Mapping[str, jax.Array],
        *,
        rng: jax.Array | None = None,
        train: bool = False,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Eq. (1) on one batch. pi0.5 is frozen: its parameters enter under stop_gradient, so their
        gradient is exactly zero; train with `partition.split(params, "stage1")` so they are not even
        differentiated (and get no optimizer state). `train=True` (needs the step key `rng`) augments
        pi0.5's images as openpi does and applies the config's dropout, each from its own key (see
        DROPOUT_STREAM); `train=False` is deterministic."""
        validate_inputs(self.config, obs, sensors)
        if train and rng is None:
            raise ValueError("stage1_loss(train=True) needs the step key rng (image augmentation, dropout)")
        c = self.config.psr
        check_targets(targets, obs.batch_size, c.horizon, c.ft_channels, c.effort_channels, c.action_dim)
        # pi0.5 parameters present (all of them, or only SigLIP: `partition.frozen_used(frozen, "stage1")`).
        frozen_pi05 = jax.lax.stop_gradient({k: params[k] for k in partition.PI05_KEYS if k in params})
        obs = preprocess_observation(obs, self.config.pi05, rng=augmentation_key(rng) if train else None, train=train)
        tokens, masks = self.pi05.embed_images(frozen_pi05, obs)
        k_enc, k_dec = jax.random.split(dropout_key(rng)) if train else (None, None)
        encoded = self.encode(params, jax.lax.stop_gradient(tokens), masks, sensors, deterministic=not train, dropout_rng=k_enc)
        pred = self.predict(params, encoded, sensors, dropout_rng=k_dec)
        loss, metrics = prediction_loss(pred, targets, encoded.route_loss, self.config.psr)
        return loss, {**metrics, **{k: v for k, v in encoded.metrics.items() if k != "route_loss"}}

    def predict(self, params: Params, encoded: EncoderOutput, sensors: SensorHistory, *,
                dropout_rng: jax.Array | None = None) -> Predictions:
        """The prediction decoder's Stage-1 targets from Z (normalized space); with `decoder.residual` the F/T
        and effort heads' changes are added to the last observed frame. `dropout_rng`: the decoder's dropout
        (training); None is deterministic."""
        history = (sensors.ft_history, sensors.joint_effort_history, sensors.history_mask)
        pred = self.decoder.apply({"params": params["psr_decoder"]}, encoded.z, encoded.z_mask,
                                  deterministic=dropout_rng is None, history=history,
                                  rngs=None if dropout_rng is None else {"dropout": dropout_rng})
        if self.config.psr.decoder.residual:
            pred = add_last_observed(pred, *history)
        return pred

    # ---- inference ----

    def sample_actions(self, params: Params, rng: jax.Array, obs: Observation, sensors: SensorHistory, *,
                       num_steps: int = 10, noise: Float[Array, "B S A"] | None = None,
                       cache_z: bool = True) -> Float[Array, "B S A"]:
        """Actions from noise by Euler flow. With `cache_z` (the default and the paper's scheme) Z and
        the injection K/V are computed once; `cache_z=False` recomputes them at every flow step, which
        exists only to measure what the cache saves."""
        return self._sample(params, rng, obs, sensors, num_steps, noise, hook_per_step=not cache_z)
