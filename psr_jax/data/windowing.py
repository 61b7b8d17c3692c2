"""Training windows at step t of an episode (paper Sec. III-A), in the layout of `schema.py`.

With h = `history`, k = `action_horizon`, p = `prediction_horizon`, T = episode length, A = the model's
action dimension, J = the robot's joint count and A_raw its action dimension, the window at step t holds

    history    frames t-h+1 .. t        ft / joint state / joint effort; `history_mask` = index >= 0
    actions    steps  t .. t+k-1        `action_pad_mask` = index <= T-1
    future     steps  t+1 .. t+p        F/T and effort targets; `future_mask` = index <= T-1
    displacement  s_{t+p} - s_t         raw joint units, normalized with the task's displacement stats
                                        for p (`normalization.py`); `displacement_mask` all False if t+p > T-1
    displacement_zero  normalize(0)     the zero displacement in that space (the persistence baseline)
    state      s_t                      the current normalized joint state (pi0.5 reads it via the prompt)

Edges are never filled silently: every padded time step is False in its mask. What the padded slots hold
is `WindowConfig.pad`: "edge" repeats the nearest frame inside the episode (octo's and LeRobot's choice;
harmless for a loss that ignores the mask), "zero" writes zeros. Joint-state, action and displacement
vectors are padded from J (A_raw) to A with zeros; `joint_mask` / `action_mask` are True on the real dims.
Effort is padded with zeros to `effort_dim` and F/T to `ft_dim` when those are set; `effort_mask` /
`ft_mask` are True on the real channels (the sim's 14 efforts under the paper's 20: 14 True, 6 False; a
dataset without efforts: all False, the whole stream masked), so the Stage-1 loss and the encoder ignore
the padded ones.

Delta actions (`WindowConfig.delta_action_mask`, `delta_actions.py`, openpi's convention): on the masked
channels the chunk is a[t+i] - s_t, s_t the raw joint state at the window's step t (the state the chunk
starts from), taken in raw units and then normalized with the task's delta stats for k; the other
channels (grippers) stay absolute. An empty / all-False mask is the absolute targets, as before.

Input channel masks (`prepare_episode(..., input_masks=...)`, a task's channel config in the dataset
manifest): channels that only fingerprint an episode (an idle arm's joint state, effort and F/T) are
masked like padded ones (False in `joint_mask` / `effort_mask` / `ft_mask`), so every consumer ignores
them bit for bit; the data stays as recorded.

Normalization happens once per episode (`normalization.TaskNormalizer`) before any window is cut, so the
history, targets and actions of a window share the very same per-task q01/q99.

Images (`images/<cam>` float32[H, W, 3] in [-1, 1], `image_masks/<cam>`) are resized with padding to
`image_size` exactly as openpi's pi0.5 pipeline does (`images.py`).

Shape letters: t episode steps; h history; k action horizon; p prediction horizon; a model action dim.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Callable, Collection, Mapping
from typing import Any, Literal

import numpy as np
from jaxtyping import Bool, Float, UInt8

from openpi_bridge.errors import lookup
from openpi_bridge.norm_stats import NormStats, quantile_normalize
from psr_jax.data.delta_actions import is_delta, resolve_mask, to_delta
from psr_jax.data.episode import Episode, EpisodeError
from psr_jax.data.images import resize_with_pad, to_model_range
from psr_jax.data.normalization import TaskNormalizer
from psr_jax.data.schema import CAMERAS

Window = dict[str, Any]
"""One window: schema keys -> numpy arrays (`images` / `image_masks` are dicts by camera)."""


@dataclasses.dataclass(frozen=True)
class WindowConfig:
    """How windows are cut; build it from the model's config (`from_psr`) so the sizes agree."""

    history: int = 12  # h; paper: 12 frames (0.4 s at 30 Hz)
    action_horizon: int = 30  # k; paper: k = 30
    prediction_horizon: int = 30  # p; paper: p = 30
    action_dim: int = 32  # A; pi0.5's action dimension, joints and actions are zero-padded to it
    effort_dim: int | None = None  # C_eff of the model; None: the episode's own effort channel count
    ft_dim: int | None = None  # C_ft of the model; None: the episode's own F/T channel count
    image_size: tuple[int, int] = (224, 224)  # pi0.5's SigLIP resolution (H, W)
    cameras: tuple[str, ...] = CAMERAS  # pi0.5's camera order
    pad: Literal["edge", "zero"] = "edge"  # what masked time steps hold (see the module docstring)
    # Shortest usable episode; None: max(k, p + 1), so that the window at t = 0 has a full action chunk
    # and a full future. Shorter episodes are an error (naming the episode), never skipped quietly.
    min_episode_steps: int | None = None
    # Action channels predicted relative to the joint state at t (delta_actions.py); () or all False:
    # absolute targets (stored as ()). Shorter than the action dim: padded with False.
    delta_action_mask: tuple[bool, ...] = ()

    def __post_init__(self) -> None:
        mask = tuple(bool(b) for b in self.delta_action_mask)
        object.__setattr__(self, "delta_action_mask", mask if any(mask) else ())  # one form of "absolute"
        for name in ("history", "action_horizon", "prediction_horizon", "action_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"WindowConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.pad not in ("edge", "zero"):
            raise ValueError(f"WindowConfig.pad must be 'edge' or 'zero', got {self.pad!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"WindowConfig.image_size must be (H, W) >= 1, got {self.image_size}")
        for name in ("effort_dim", "ft_dim"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ValueError(f"WindowConfig.{name} must be >= 1 or None, got {getattr(self, name)}")

    @property
    def required_steps(self) -> int:
        if self.min_episode_steps is not None:
            return self.min_episode_steps
        return max(self.action_horizon, self.prediction_horizon + 1)

    @classmethod
    def from_psr(cls, psr_config: Any, **overrides: Any) -> WindowConfig:
        """The window a `psr_jax.config.PSRConfig` consumes (history, p = k = horizon, A, C_eff)."""
        fields = dict(history=psr_config.history, action_horizon=psr_config.horizon,
                      prediction_horizon=psr_config.horizon, action_dim=psr_config.action_dim,
                      effort_dim=psr_config.effort_channels, ft_dim=psr_config.ft_channels)
        return cls(**{**fields, **overrides})

    def replace(self, **changes: Any) -> WindowConfig:
        return dataclasses.replace(self, **changes)


PRESETS: Mapping[str, Callable[[], WindowConfig]] = types.MappingProxyType({
    "paper": WindowConfig,  # h = 12, p = k = 30, A = 32, 224 px
    # CPU tests: short horizons and small images, so hand-computed indices stay readable.
    "tiny": lambda: WindowConfig(history=3, action_horizon=4, prediction_horizon=4, action_dim=10, image_size=(24, 24)),
})


def get_window_config(name: str, **overrides: Any) -> WindowConfig:
    cfg = lookup(PRESETS, name, "window preset")()
    return cfg.replace(**overrides) if overrides else cfg


@dataclasses.dataclass(frozen=True, eq=False)
class DeltaTargets:
    """What a window needs to cut delta-action targets: the raw actions and joint state, the mask, the
    per-channel stats the deltas are normalized with (`TaskNormalizer.action_stats`)."""

    mask: Bool[np.ndarray, " a_raw"]
    actions: Float[np.ndarray, "t a_raw"]
    joint_state: Float[np.ndarray, "t j"]
    stats: NormStats


INPUT_MASK_FIELDS: tuple[str, str, str] = ("ft", "joint_state", "joint_effort")
"""The streams an input channel mask (a task's channel config) may cover, by episode field name."""


def input_mask(masks: Mapping[str, Any] | None, field: str, n: int, width: int) -> Bool[np.ndarray, " w"]:
    """bool[width]: the first n channels real, and among them those the channel config keeps (all if none)."""
    out = np.arange(width) < n
    given = None if masks is None else masks.get(field)
    if given is not None:
        g = np.asarray(list(given), bool)
        if g.shape[0] != n:
            raise ValueError(f"input channel mask {field!r}: {g.shape[0]} entries for {n} channels")
        out[:n] &= g
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeStreams:
    """An episode's normalized, dimension-padded sensor streams: everything a window needs but images."""

    name: str
    task: str
    language_instruction: str
    ft: Float[np.ndarray, "t c_ft"]
    joint_state: Float[np.ndarray, "t a"]  # padded J -> A with zeros
    joint_effort: Float[np.ndarray, "t c_eff"]
    actions: Float[np.ndarray, "t a"]  # padded A_raw -> A with zeros
    joint_mask: Bool[np.ndarray, " a"]
    action_mask: Bool[np.ndarray, " a"]
    ft_mask: Bool[np.ndarray, " c_ft"] | None = None  # True on real F/T channels; None: all real
    effort_mask: Bool[np.ndarray, " c_eff"] | None = None  # True on real effort channels; None: all real
    # Per step t: normalized s_{min(t+p, T-1)} - s_t padded to A, and normalize(0) padded to A. None when
    # only histories are needed (a served policy), then windows carry no displacement keys.
    displacement: Float[np.ndarray, "t a"] | None = None
    displacement_zero: Float[np.ndarray, " a"] | None = None
    delta: DeltaTargets | None = None  # delta-action targets: cut per window from the raw streams

    @property
    def num_steps(self) -> int:
        return int(self.ft.shape[0])


def _pad_dim(x: np.ndarray, dim: int, key: str, name: str, what: str) -> np.ndarray:
    if x.shape[-1] > dim:
        raise EpisodeError(name, key, f"{x.shape[-1]} channels do not fit the model's {what} {dim}")
    return np.pad(x, [(0, 0), (0, dim - x.shape[-1])]).astype(np.float32)


def prepare_episode(episode: Episode, normalizer: TaskNormalizer, config: WindowConfig,
                    input_masks: Mapping[str, Any] | None = None) -> EpisodeStreams:
    """Normalizes an episode with its task's stats and pads joints/actions to A (checks its length).

    `input_masks` ({field: bool[C]} for fields of `INPUT_MASK_FIELDS`, e.g. the task's channel config):
    channels to mask as inputs (see the module docstring); None: every real channel."""
    n = episode.num_steps
    if n < config.required_steps:
        raise EpisodeError(episode.name, "steps",
                           f"episode has {n} steps, shorter than the horizon: windows need at least {config.required_steps} "
                           f"(k={config.action_horizon}, p={config.prediction_horizon})")
    norm = normalizer.normalize_episode(episode)
    a = config.action_dim
    effort, ft = norm["joint_effort"], norm["ft"]
    if config.effort_dim is not None:
        effort = _pad_dim(effort, config.effort_dim, "steps/observation/joint_effort", episode.name, "effort_dim")
    if config.ft_dim is not None:
        ft = _pad_dim(ft, config.ft_dim, "steps/observation/ft", episode.name, "ft_dim")
    j, a_raw = episode.joint_state.shape[1], episode.action.shape[1]
    # Terminal displacement from the raw joint state (paper: its own per-task q01/q99 for this p).
    p = config.prediction_horizon
    end = np.minimum(np.arange(n) + p, n - 1)
    disp = normalizer.normalize_displacement(episode.task, p, episode.joint_state[end] - episode.joint_state,
                                             episode=episode.name)
    if config.pad == "zero":
        disp = np.where((np.arange(n) + p <= n - 1)[:, None], disp, 0.0).astype(np.float32)
    zero = normalizer.displacement_zero(episode.task, p)[None]
    delta = None
    if is_delta(config.delta_action_mask):
        try:
            mask = resolve_mask(config.delta_action_mask, a_raw, j)
        except ValueError as e:
            raise EpisodeError(episode.name, "steps/action", str(e)) from None
        stats = normalizer.action_stats(episode.task, mask, config.action_horizon, episode=episode.name)
        delta = DeltaTargets(mask, np.asarray(episode.action, np.float32), np.asarray(episode.joint_state, np.float32), stats)
    return EpisodeStreams(
        name=episode.name,
        task=episode.task,
        language_instruction=episode.language_instruction,
        ft=ft,
        joint_state=_pad_dim(norm["joint_state"], a, "steps/observation/joint_state", episode.name, "action_dim"),
        joint_effort=effort,
        actions=_pad_dim(norm["action"], a, "steps/action", episode.name, "action_dim"),
        joint_mask=input_mask(input_masks, "joint_state", j, a),
        action_mask=np.arange(a) < a_raw,
        ft_mask=input_mask(input_masks, "ft", episode.ft.shape[1], ft.shape[1]),
        effort_mask=input_mask(input_masks, "joint_effort", episode.joint_effort.shape[1], effort.shape[1]),
        displacement=_pad_dim(disp, a, "steps/observation/joint_state", episode.name, "action_dim"),
        displacement_zero=_pad_dim(zero, a, "steps/observation/joint_state", episode.name, "action_dim")[0],
        delta=delta,
    )


def delta_chunk(delta: DeltaTargets, t: int, idx: np.ndarray, valid: np.ndarray, width: int, pad: str) -> np.ndarray:
    """The normalized delta-action chunk of the window at t (chunk steps idx), padded to `width` dims."""
    raw = delta.actions[np.clip(idx, 0, delta.actions.shape[0] - 1)]
    out = quantile_normalize(to_delta(raw, delta.joint_state[t], delta.mask), delta.stats, key="actions").astype(np.float32)
    out = np.pad(out, [(0, 0), (0, width - out.shape[1])])
    if pad == "zero":
        out = np.where(valid[:, None], out, 0).astype(np.float32)
    return out


def _take(x: np.ndarray, idx: np.ndarray, valid: np.ndarray, pad: str) -> np.ndarray:
    """x[idx] with idx clamped into the episode; invalid rows zeroed when pad == "zero"."""
    out = x[np.clip(idx, 0, x.shape[0] - 1)]
    if pad == "zero":
        out = np.where(valid[:, None], out, 0).astype(x.dtype)
    return out


def sensor_window(streams: EpisodeStreams, t: int, config: WindowConfig) -> Window:
    """Every schema key of the window at step t except images and the prompt (numpy, per example)."""
    n = streams.num_steps
    if not 0 <= t < n:
        raise IndexError(f"episode {streams.name!r}: step {t} outside [0, {n - 1}]")
    h, k, p = config.history, config.action_horizon, config.prediction_horizon
    hist = t - h + 1 + np.arange(h)  # frames t-h+1 .. t
    act = t + np.arange(k)  # steps t .. t+k-1
    fut = t + 1 + np.arange(p)  # steps t+1 .. t+p
    hist_ok, act_ok, fut_ok = hist >= 0, act <= n - 1, fut <= n - 1
    disp_ok = t + p <= n - 1
    s_t = streams.joint_state[t]
    window = {
        "ft_history": _take(streams.ft, hist, hist_ok, config.pad),
        "joint_state_history": _take(streams.joint_state, hist, hist_ok, config.pad),
        "joint_effort_history": _take(streams.joint_effort, hist, hist_ok, config.pad),
        "history_mask": hist_ok,
        "joint_mask": streams.joint_mask,
        "state": s_t,
        "actions": (_take(streams.actions, act, act_ok, config.pad) if streams.delta is None
                    else delta_chunk(streams.delta, t, act, act_ok, streams.actions.shape[1], config.pad)),
        "action_mask": streams.action_mask,
        "action_pad_mask": act_ok,
        "future_ft": _take(streams.ft, fut, fut_ok, config.pad),
        "future_effort": _take(streams.joint_effort, fut, fut_ok, config.pad),
        "future_mask": fut_ok,
        "ft_mask": _all_real(streams.ft_mask, streams.ft),
        "effort_mask": _all_real(streams.effort_mask, streams.joint_effort),
    }
    if streams.displacement is not None:
        # s_{t+p} - s_t (paper: terminal displacement target); past the end it is masked out entirely.
        window["displacement"] = streams.displacement[t]
        window["displacement_mask"] = streams.joint_mask & disp_ok
        window["displacement_zero"] = streams.displacement_zero
    return window


def _all_real(mask: np.ndarray | None, x: np.ndarray) -> np.ndarray:
    return np.ones(x.shape[1], bool) if mask is None else mask


def image_window(frames: Mapping[str, UInt8[np.ndarray, "h w 3"]], config: WindowConfig,
                 absent: Collection[str] = ()) -> Window:
    """{"images": {cam: float32[H, W, 3] in [-1, 1]}, "image_masks": {cam: bool}} for the configured cameras.

    A camera in `absent` (one the dataset does not have, e.g. a one-arm robot's second wrist) gets a
    black image with its mask False, as openpi does for a missing camera; any other missing camera is an error.
    """
    height, width = config.image_size
    images, masks = {}, {}
    for cam in config.cameras:
        if cam in absent:
            images[cam] = to_model_range(np.zeros((height, width, 3), np.uint8))
            masks[cam] = np.False_
            continue
        if cam not in frames:
            raise KeyError(f"image_window: camera {cam!r} missing; got {sorted(frames)}")
        images[cam] = to_model_range(resize_with_pad(frames[cam], height, width))
        masks[cam] = np.True_
    return {"images": images, "image_masks": masks}


def window_starts(num_steps: int, config: WindowConfig) -> np.ndarray:
    """Steps t at which windows are cut: every step of the episode (masks handle the tail)."""
    del config  # every step: openpi / LeRobot train on every frame, and the masks mark what is missing
    return np.arange(num_steps)


def make_window(
    episode: Episode,
    t: int,
    normalizer: TaskNormalizer,
    config: WindowConfig,
    *,
    with_images: bool = True,
    tokenizer: Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> Window:
    """The full window at step t of one episode (convenience; the loader caches `prepare_episode`)."""
    streams = prepare_episode(episode, normalizer, config)
    win = sensor_window(streams, t, config)
    if with_images:
        win |= image_window({c: episode.images[c][t] for c in config.cameras}, config)
    if tokenizer is not None:
        win |= tokenize(streams, win["state"], tokenizer)
    return win


def tokenize(streams: EpisodeStreams, state: np.ndarray,
             tokenizer: Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]) -> Window:
    """`tokenized_prompt` / `tokenized_prompt_mask` from a pi0.5 tokenizer (prompt, normalized state).

    The tokenizer sees the J real joints only: openpi tokenizes the state before padding it to A.
    """
    tokens, mask = tokenizer(streams.language_instruction, state[streams.joint_mask])
    return {"tokenized_prompt": np.asarray(tokens, np.int32), "tokenized_prompt_mask": np.asarray(mask, bool)}
