"""Training configuration: one frozen dataclass tree per run, presets, and `--set KEY=VALUE` overrides.

    TrainConfig
      stage, method, steps, seed, frozen_dtype, remat, rng_impl, save_every, keep, log_every, eval_every, ...
      pi05       openpi_bridge.config.Pi05Config        (the pi0.5 the checkpoint was trained as)
      psr        psr_jax.config.PSRConfig               (encoder, decoder, Eq. (1) weights)
      injection  psr_jax.injection.InjectionConfig      (Eq. (3) sites and sizes)
      optimizer  OptimizerConfig                        (AdamW + openpi's warmup-cosine schedule)
      data       DataConfig                             (global batch, loader, tokenizer)
      sharding   ShardingConfig                         (--mesh, FSDP size threshold)
      policy     PolicyConfig                           (the Stage-2 policy/ written at the end)

`method` is the Stage-2 method (`psr_jax.methods.METHODS`: pi05, forcevla, forcevla2, psr_vla; Stage 1 is
PSR-VLA's only); every method reads the same batches, whose sizes `psr` gives.
`pi05`, `psr` and `injection` together are the PSR-VLA model config (`TrainConfig.model`), so
`--set psr.width=64`, `--set injection.alignment=shared_z6` or `--set pi05.dtype=float32` reach it.
Compute dtypes are `pi05.dtype` (pi0.5's activations) and `psr.dtype` (the encoder's); trained leaves keep
float32 master copies, the frozen part can be held in bfloat16 with `frozen_dtype`.

Presets (`preset(name, stage)`): `sim_tiny` (the embedded openpi fixture's pi0.5 + a tiny PSR encoder,
sized for 2 CPU cores; global batch 8 so it divides over 8 simulated devices; the fast tests' preset), `sim`
(a randomly initialized pi0.5 at the simulator's native 64 px + a PSR encoder in proportion, batch 32, the
policy size for CPU runs; no --pi05 needed) and `paper` (pi05_base + the
paper's PSR preset and recipe: batch 32, AdamW, 5k warmup to 2e-5, cosine to 2e-6; Stage 1 10k steps,
Stage 2 30k steps, parameter EMA 0.99 as openpi).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import pathlib
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal

from openpi_bridge.config import PALIGEMMA_VOCAB_SIZE, Pi05Config, pi05_preset
from openpi_bridge.errors import ConfigError as _BaseConfigError
from openpi_bridge.errors import lookup
from psr_jax.config import PSRConfig, get_config
from psr_jax.injection import InjectionConfig
from psr_jax.psr_vla import PSRVLAConfig, tiny_config_for, vla_preset

Stage = Literal["stage1", "stage2"]
STAGES: tuple[str, ...] = ("stage1", "stage2")
_REPO = pathlib.Path(__file__).resolve().parents[1]
EMBEDDED_PI05 = _REPO / "tests" / "fixtures" / "openpi_pi05_tiny_a"
"""The embedded openpi checkpoint: a tiny *test* model (random weights), not a trained pi0.5."""

# Fields that may differ between the run that wrote a checkpoint and the one resuming it.
# policy.dtype shapes only the policy/ written at the end: a finished run rerun with another one rewrites it.
RESUMABLE_FIELDS: frozenset[str] = frozenset({"steps", "save_every", "keep", "log_every", "eval_every",
                                              "policy.dtype"})
# Fields added after runs were written: an old config.json without one had this value.
ADDED_FIELDS: Mapping[str, Any] = types.MappingProxyType({
    "method": "psr_vla", "pi05_seed": None, "pi05.augment_geometry": 1.0, "optimizer.ema_decay": None,
    # written before delta actions: absolute joint targets, every input channel
    "data.delta_action_mask": [], "data.action_space": "joint", "data.input_channel_masks": "dataset",
})


class ConfigError(_BaseConfigError):
    """A bad preset name or `--set` override (the message names the closest field); an `ExpectedError`."""


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW with openpi's `CosineDecaySchedule` (optax.warmup_cosine_decay_schedule) and clipping.

    openpi's schedule, exactly: it starts at `peak_lr / (warmup_steps + 1)` (so step 0 already moves the
    parameters), rises linearly to `peak_lr` at step `warmup_steps`, then follows a cosine to `decay_lr`
    at step `decay_steps`. `decay_steps` counts from step 0, warmup included (optax's and openpi's reading),
    and the rate stays at `decay_lr` after it.

    The paper's "5,000-step warmup to 2e-5 followed by a 50,000-step cosine to 2e-6" is, in that reading,
    warmup_steps = 5_000 and decay_steps = 55_000 (the cosine runs from step 5k to step 55k). Neither stage
    reaches its end (Stage 1 stops at 10k, Stage 2 at 30k), as in the paper.
    """

    peak_lr: float = 2e-5  # paper
    decay_lr: float = 2e-6  # paper
    warmup_steps: int = 5_000  # paper
    decay_steps: int = 55_000  # paper: 5k warmup + a 50k cosine, in openpi's convention (see above)
    weight_decay: float = 1e-10  # openpi's AdamW default (effectively none)
    b1: float = 0.9  # openpi's AdamW defaults
    b2: float = 0.95
    eps: float = 1e-8
    clip_global_norm: float = 1.0  # openpi clips gradients at global norm 1.0
    # Decay of the trainable parameters' exponential moving average, which the run evaluates and serves
    # (psr_train.step.TrainState.ema). None: none kept (the default, and what a config.json written before
    # this field meant); the paper preset: 0.99, openpi's TrainConfig default for pi0.5 fine-tuning.
    ema_decay: float | None = None

    def __post_init__(self) -> None:
        if not self.peak_lr > 0 or self.decay_lr < 0:
            raise ConfigError(f"optimizer: need peak_lr > 0 and decay_lr >= 0, got {self.peak_lr}, {self.decay_lr}")
        if self.warmup_steps < 0 or self.decay_steps <= self.warmup_steps:
            raise ConfigError(f"optimizer: need 0 <= warmup_steps < decay_steps, got {self.warmup_steps}, "
                              f"{self.decay_steps}")
        if self.ema_decay is not None and not 0.0 <= self.ema_decay < 1.0:
            raise ConfigError(f"optimizer.ema_decay must be in [0, 1) or None, got {self.ema_decay}")
        if not self.clip_global_norm > 0:
            raise ConfigError(f"optimizer.clip_global_norm must be > 0, got {self.clip_global_norm}")

    def schedule(self):
        import optax

        return optax.warmup_cosine_decay_schedule(
            init_value=self.peak_lr / (self.warmup_steps + 1),
            peak_value=self.peak_lr,
            warmup_steps=self.warmup_steps,
            decay_steps=self.decay_steps,
            end_value=self.decay_lr,
        )

    def make(self):
        import optax

        adamw = optax.adamw(self.schedule(), b1=self.b1, b2=self.b2, eps=self.eps, weight_decay=self.weight_decay)
        return optax.chain(optax.clip_by_global_norm(self.clip_global_norm), adamw)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    batch_size: int = 32  # paper: global batch 32 (over all hosts and devices)
    seed: int = 0  # shuffling: epoch e visits the windows in default_rng((seed, e)).permutation
    num_workers: int = 2  # threads building one batch's windows
    prefetch: int = 2  # batches prepared ahead
    eval_batches: int = 4  # held-out batches per evaluation (each of batch_size windows; 0: no evaluation)
    # SentencePiece model of the prompts. None: train one on the training split's prompts (only for test
    # checkpoints such as the embedded one, whose vocabulary is not PaliGemma's); written to RUN_DIR.
    tokenizer: str | None = None
    tokenizer_vocab: int = 1024  # upper bound of the trained tokenizer's pieces (<= pi05.vocab_size)
    # Action channels learned relative to the joint state at the window's step (openpi's delta actions,
    # psr_jax.data.delta_actions). None: the dataset's (its manifest's delta_action_mask); () absolute. A run
    # records the resolved mask (`resolve_data`), and its policy too, so it is never executed in another space.
    delta_action_mask: tuple[bool, ...] | None = None
    # "joint" | "tcp_delta": what the actions are; None: the dataset's. Recorded like the mask.
    action_space: str | None = None
    # "dataset": mask the inputs the dataset's per-task channel config masks (an idle arm's channels);
    # "none": every channel.
    input_channel_masks: Literal["dataset", "none"] = "dataset"

    def __post_init__(self) -> None:
        if self.delta_action_mask is not None:
            object.__setattr__(self, "delta_action_mask", tuple(bool(b) for b in self.delta_action_mask))
        if self.action_space is not None and self.action_space not in ("joint", "tcp_delta"):
            raise ConfigError(f"data.action_space must be 'joint' or 'tcp_delta' (or none: the dataset's), got "
                              f"{self.action_space!r}")
        if self.input_channel_masks not in ("dataset", "none"):
            raise ConfigError(f"data.input_channel_masks must be 'dataset' or 'none', got {self.input_channel_masks!r}")
        for name in ("batch_size", "num_workers", "tokenizer_vocab"):
            if getattr(self, name) < 1:
                raise ConfigError(f"data.{name} must be >= 1, got {getattr(self, name)}")
        if self.eval_batches < 0 or self.prefetch < 0:
            raise ConfigError(f"data.eval_batches and data.prefetch must be >= 0, got {self.eval_batches}, "
                              f"{self.prefetch}")


def resolve_data(config: TrainConfig, dataset: Any) -> TrainConfig:
    """`config` with `data.delta_action_mask` / `data.action_space` taken from the dataset where None: what
    the run's config.json records (a mask as long as the dataset's actions; no True entry: ())."""
    from psr_jax.data.delta_actions import resolve_mask

    d = config.data
    given = dataset.delta_action_mask if d.delta_action_mask is None else d.delta_action_mask
    try:
        mask = resolve_mask(given, dataset.spec.action_dim, dataset.spec.joint_dim, where="data.delta_action_mask")
    except ValueError as e:
        raise ConfigError(str(e)) from None
    data = dataclasses.replace(d, delta_action_mask=tuple(mask.tolist()) if mask.any() else (),
                               action_space=dataset.action_space if d.action_space is None else d.action_space)
    return dataclasses.replace(config, data=data)


@dataclasses.dataclass(frozen=True)
class ShardingConfig:
    mesh: str = ""  # "batch=B,fsdp=F"; "" puts every device on fsdp
    min_size: int = 2**20  # leaves with fewer elements are replicated (psr_jax.sharding.fsdp_spec)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """The served policy Stage 2 writes (RUN_DIR/policy/). bfloat16 halves it (a paper PSR-VLA: ~9 GB
    instead of ~18 GB, so it fits one 16 GB card); `load_policy` and `psr serve` then run in bfloat16."""

    dtype: Literal["float32", "bfloat16"] = "float32"  # floating-point parameters of the saved policy

    def __post_init__(self) -> None:
        if self.dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"policy.dtype must be float32 or bfloat16, got {self.dtype!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    stage: Stage
    steps: int
    pi05: Pi05Config
    psr: PSRConfig
    injection: InjectionConfig = dataclasses.field(default_factory=InjectionConfig)
    optimizer: OptimizerConfig = dataclasses.field(default_factory=OptimizerConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    sharding: ShardingConfig = dataclasses.field(default_factory=ShardingConfig)
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    seed: int = 0  # PSR init and the per-step key (step n draws from fold_in(key(seed), n))
    rng_impl: str = "threefry2x32"  # threefry: the same draws on any mesh (partitionable)
    frozen_dtype: Literal["float32", "bfloat16"] = "float32"  # dtype of the frozen leaves (Stage-1 pi0.5)
    remat: bool = True  # rematerialize pi0.5's layers in the backward pass (memory for compute)
    save_every: int = 1000  # steps between checkpoints (0: only at the end)
    keep: int = 2  # checkpoints kept
    log_every: int = 10  # steps between metrics.jsonl rows
    eval_every: int = 1000  # steps between held-out evaluations (0: only before and after training)
    eval_flow_steps: int = 10  # Euler steps of sample_actions in the Stage-2 evaluation (openpi's default)
    method: str = "psr_vla"  # the Stage-2 method (psr_jax.methods.METHODS); Stage 1 trains PSR-VLA's encoder
    # A randomly initialized pi0.5 drawn from this seed when no --pi05 checkpoint is given (None: --pi05 is
    # required); written to RUN_DIR/pi05_params/, which Stage 2's --init reads (psr_train.pi05_source).
    pi05_seed: int | None = None

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ConfigError(f"stage must be one of {STAGES}, got {self.stage!r}")
        from psr_jax.methods import check_method

        try:
            check_method(self.method)
        except ValueError as e:
            raise ConfigError(f"method: {e}") from None
        if self.stage == "stage1" and self.method != "psr_vla":
            raise ConfigError(f"method {self.method!r} has no Stage 1 (Stage 1 pretrains PSR-VLA's encoder); "
                              f"train it with psr train stage2 --method {self.method}")
        for name in ("steps", "keep", "log_every", "eval_flow_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("save_every", "eval_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.frozen_dtype not in ("float32", "bfloat16"):
            raise ConfigError(f"frozen_dtype must be float32 or bfloat16, got {self.frozen_dtype!r}")
        if self.rng_impl not in ("threefry2x32", "rbg", "unsafe_rbg"):
            raise ConfigError(f"rng_impl must be threefry2x32, rbg or unsafe_rbg, got {self.rng_impl!r}")
        try:
            self.model  # noqa: B018  (the cross-part shape rules of PSRVLAConfig)
        except ValueError as e:
            raise ConfigError(str(e)) from None

    @property
    def requires_tokenizer(self) -> bool:
        """True when pi0.5 embeds PaliGemma's vocabulary (a real openpi checkpoint): then `data.tokenizer`
        must be PaliGemma's SentencePiece model, since a tokenizer trained on the prompts would feed ids that
        mean nothing to the loaded embedding. A test model with its own small vocabulary (the embedded
        fixture) may train one."""
        return self.pi05.vocab_size == PALIGEMMA_VOCAB_SIZE

    @property
    def model(self) -> PSRVLAConfig:
        return PSRVLAConfig(pi05=self.pi05, psr=self.psr, injection=self.injection)

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainConfig:
        return _build(cls, d, "config")


# -------------------------------------------------------------------------------------------------
# Presets


def _sim_tiny(stage: Stage) -> TrainConfig:
    """The embedded fixture's pi0.5 (action horizon 10, 224 px, vocabulary 1024) + the tiny PSR encoder
    fitted to it and to the simulator's channels (12 F/T, 14 joint efforts), sized for 2 CPU cores.

    The step counts and learning rates are the demo's (ours: a from-scratch tiny encoder learns at a far
    higher rate than the paper's 2e-5 for a 1.17 B encoder); every one is a field, retune with --set."""
    meta = json.loads((EMBEDDED_PI05 / "meta.json").read_text())
    pi05 = Pi05Config.from_fixture_meta(meta)
    base = tiny_config_for(pi05)
    psr = base.psr.replace(history=12, ft_channels=12, effort_channels=14)
    stage1 = stage == "stage1"
    steps = 300 if stage1 else 100
    optimizer = OptimizerConfig(peak_lr=1e-3 if stage1 else 3e-4, decay_lr=1e-4 if stage1 else 3e-5,
                                warmup_steps=10, decay_steps=steps)
    return TrainConfig(
        stage=stage, steps=steps, pi05=pi05, psr=psr, injection=base.injection, optimizer=optimizer,
        data=DataConfig(batch_size=8, eval_batches=4, num_workers=2, prefetch=2),
        sharding=ShardingConfig(mesh="", min_size=2**20), remat=False, save_every=100, keep=2, log_every=1,
        eval_every=100, eval_flow_steps=10,
    )


SIM_HORIZON = 30  # p = k of the `sim` preset: the paper's 30 steps (1.0 s at 30 Hz)


def _sim(stage: Stage) -> TrainConfig:
    """pi0.5 at the simulator's native 64 px (`pi05_sim`: 16 tokens per camera, no resize to 224, head-camera
    crop/rotation off) drawn from `pi05_seed` (no checkpoint) + the PSR encoder in proportion (`sim`), fitted
    to the simulator's channels (12 F/T, 14 joint efforts); global batch 32, sized for 2 CPU cores.

    Horizons: the paper's p = k = SIM_HORIZON = 30 (1.0 s at 30 Hz; `pi05_sim` and the PSR `sim` encoder are
    sized at 10): Stage 1 forecasts, and Stage 2 predicts chunks, over the paper's second, where
    persistence is no longer nearly the answer. Measured on 2 CPU cores at load average 5.6-8.7 (docs/stage1.md):
    a Stage-1 step 0.25 s at 10 -> 0.37 s at 30, a Stage-2 step 1.28 s -> 1.15 s (the same within the load's
    spread: 20 more action tokens beside a 88-token prefix); compiles 66 -> 98 s and 111 -> 138 s.

    Steps and learning rates are a starting point (those of `sim_tiny`, more steps); every one is a field."""
    base = vla_preset("sim")
    pi05 = base.pi05.replace(action_horizon=SIM_HORIZON)
    psr = base.psr.replace(ft_channels=12, effort_channels=14, horizon=SIM_HORIZON)
    stage1 = stage == "stage1"
    steps = 2000 if stage1 else 3000
    optimizer = OptimizerConfig(peak_lr=1e-3 if stage1 else 3e-4, decay_lr=1e-4 if stage1 else 3e-5,
                                warmup_steps=100, decay_steps=steps)
    return TrainConfig(
        stage=stage, steps=steps, pi05=pi05, psr=psr, injection=base.injection, optimizer=optimizer,
        data=DataConfig(batch_size=32, eval_batches=4, num_workers=2, prefetch=2),
        sharding=ShardingConfig(mesh="", min_size=2**20), remat=False, save_every=1000, keep=2, log_every=10,
        eval_every=1000, eval_flow_steps=10, pi05_seed=0,
    )


def _paper(stage: Stage) -> TrainConfig:
    psr = get_config("paper")
    pi05 = pi05_preset("pi05_base").replace(action_horizon=psr.horizon)
    return TrainConfig(
        stage=stage, steps=10_000 if stage == "stage1" else 30_000, pi05=pi05, psr=psr,
        optimizer=OptimizerConfig(ema_decay=0.99), data=DataConfig(batch_size=32),
    )


PRESETS: Mapping[str, Callable[[Stage], TrainConfig]] = types.MappingProxyType(
    {"sim_tiny": _sim_tiny, "sim": _sim, "paper": _paper})


def requires_checkpoint(name: str, config: TrainConfig) -> bool:
    """True when a run of preset `name` needs `--pi05` (an openpi checkpoint): it neither draws its pi0.5
    from a seed (`pi05_seed`, `sim`) nor defaults to the embedded test fixture (`sim_tiny`)."""
    return config.pi05_seed is None and name != "sim_tiny"


def preset(name: str, stage: Stage) -> TrainConfig:
    return lookup(PRESETS, name, "training preset")(stage)


# -------------------------------------------------------------------------------------------------
# --set KEY=VALUE


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(text: str, hint: Any, where: str) -> Any:
    """A command-line string as a value of the field's declared type."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Union or isinstance(hint, types.UnionType):
        if text.lower() in ("none", "null") and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(text, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: cannot parse {text!r}")
    if origin is Literal:
        if text not in args:
            raise ConfigError(f"{where}: {text!r} is not one of {list(args)}")
        return text
    if origin is tuple:
        items = [s.strip() for s in text.strip("()[]").split(",") if s.strip()]
        item = args[0] if args else str
        return tuple(_coerce(s, item, where) for s in items)
    if hint is bool:
        low = text.lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where}: expected a boolean (true/false), got {text!r}")
    if hint in (int, float):
        try:
            return hint(float(text)) if hint is int and "e" in text.lower() else hint(text)
        except ValueError:
            raise ConfigError(f"{where}: expected {hint.__name__}, got {text!r}") from None
    if hint is str or hint is Any:
        return text
    raise ConfigError(f"{where}: cannot set a field of type {hint}")


def _set_path(cls: type, tree: dict[str, Any], path: Sequence[str], text: str, done: str) -> None:
    """Sets `path` in the JSON form `tree` of dataclass `cls`, the value typed by the field's annotation."""
    hints = _hints(cls)
    name = path[0]
    where = f"{done}{name}"
    if name not in hints:
        close = difflib.get_close_matches(name, list(hints), n=1)
        hint = f"; did you mean {done}{close[0]}?" if close else ""
        raise ConfigError(f"--set {where}: {cls.__name__} has no field {name!r}{hint}")
    sub = hints[name]
    is_group = isinstance(sub, type) and dataclasses.is_dataclass(sub)
    if len(path) == 1:
        if is_group:
            raise ConfigError(f"--set {where}: is a group of fields ({', '.join(_hints(sub))}); set one")
        tree[name] = _jsonable(_coerce(text, sub, f"--set {where}"))
    else:
        if not is_group:
            raise ConfigError(f"--set {where}.{path[1]}: {where} is a single value, not a group of fields")
        _set_path(sub, tree[name], path[1:], text, f"{where}.")


def apply_overrides(config: TrainConfig, overrides: Sequence[str]) -> TrainConfig:
    """`["psr.width=64", "optimizer.peak_lr=1e-3"]` (dotted paths, values typed by the fields). All are
    applied before the config is validated, so their order does not matter."""
    if not overrides:
        return config
    tree = config.to_dict()
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. --set optimizer.peak_lr=1e-4")
        _set_path(TrainConfig, tree, key.strip().split("."), value.strip(), "")
    try:
        return TrainConfig.from_dict(tree)
    except ConfigError as e:
        raise ConfigError(f"--set {' '.join(overrides)}: {e}") from None
    except (ValueError, TypeError) as e:
        raise ConfigError(f"--set {' '.join(overrides)}: {e}") from None


# -------------------------------------------------------------------------------------------------
# JSON form and comparison


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (tuple, list)):
        return [_jsonable(v) for v in x]
    return x


def _build(cls: type, d: Any, where: str) -> Any:
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: expected a mapping for {cls.__name__}, got {type(d).__name__}")
    hints = _hints(cls)
    unknown = sorted(set(d) - set(hints))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; {cls.__name__} has {sorted(hints)}")
    kwargs = {}
    for name, value in d.items():
        hint = hints[name]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            value = _build(hint, value, f"{where}.{name}")
        elif typing.get_origin(hint) is tuple:
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[name] = value
    return cls(**kwargs)


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_differences(old: Mapping[str, Any], new: Mapping[str, Any],
                       ignore: frozenset[str] = RESUMABLE_FIELDS) -> list[str]:
    """`["optimizer.peak_lr: 0.001 (checkpoint) != 0.0003 (now)", ...]` over fields not in `ignore`."""
    a, b = _flat(_jsonable(old)), _flat(_jsonable(new))
    for key, value in ADDED_FIELDS.items():  # a run written before the field existed had its default
        a.setdefault(key, value)
        b.setdefault(key, value)
    out = []
    for key in sorted(set(a) | set(b)):
        if key in ignore:
            continue
        if a.get(key, "<absent>") != b.get(key, "<absent>"):
            out.append(f"{key}: {a.get(key, '<absent>')!r} (checkpoint) != {b.get(key, '<absent>')!r} (now)")
    return out
