"""One recorded demonstration (an RLDS episode) and its validation.

This is the hand-over format between whoever records demonstrations (the simulation suite, a user's
robot logs) and the dataset writer / windowing. It is the RLDS nesting, with every per-step field stacked
along a leading time axis. Shapes (`T` steps, `P` image side, `J` joints, `C_ft` F/T channels, `C_eff`
effort channels, `A_raw` raw action dimension):

    steps/observation/<cam>             uint8[T, P, P, 3]    one per camera in `schema.CAMERAS`
    steps/observation/ft                float32[T, C_ft]     two 6-axis wrist wrenches (paper: C_ft = 12)
    steps/observation/joint_state       float32[T, J]
    steps/observation/joint_effort      float32[T, C_eff]
    steps/action                        float32[T, A_raw]
    steps/reward                        float32[T]
    steps/is_first, is_last, is_terminal  bool[T]
    steps/language_instruction          str (one per episode; RLDS repeats it per step)
    episode_metadata/task               str
    episode_metadata/seed               int
    episode_metadata/success            bool

`Episode.from_dict` accepts exactly that nested dict (what `Episode.to_dict` returns), checks every key,
dtype, shape and value, and raises `EpisodeError` naming the episode, the step and the key.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from jaxtyping import Bool, Float, UInt8

from openpi_bridge.errors import ExpectedError
from psr_jax.data.schema import CAMERAS

SENSOR_KEYS: tuple[str, ...] = ("ft", "joint_state", "joint_effort")
"""Proprioceptive observation streams, float32[T, C] each."""

FLAG_KEYS: tuple[str, ...] = ("is_first", "is_last", "is_terminal")


class EpisodeError(ExpectedError, ValueError):
    """Bad input in an episode; the message names the episode, the step (when one is at fault) and the key."""

    def __init__(self, episode: str, key: str, message: str, step: int | None = None):
        self.episode, self.key, self.step = episode, key, step
        where = f"episode {episode!r}" + (f", step {step}" if step is not None else "") + f", key {key!r}"
        super().__init__(f"{where}: {message}")


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What every episode of one dataset must agree on. `None` means "whatever the first episode has"."""

    cameras: tuple[str, ...] = CAMERAS
    ft_channels: int | None = 12  # two 6-axis wrist F/T sensors (paper Sec. IV)
    joint_dim: int | None = None
    effort_channels: int | None = None
    action_dim: int | None = None
    image_size: tuple[int, int] | None = None  # (H, W)

    @classmethod
    def of(cls, episode: Episode, cameras: tuple[str, ...] | None = None) -> EpisodeSpec:
        """The spec an episode itself defines (used to check the rest of a dataset against the first)."""
        img = episode.images[(cameras or tuple(episode.images))[0]]
        return cls(
            cameras=tuple(cameras or episode.images),
            ft_channels=episode.ft.shape[1],
            joint_dim=episode.joint_state.shape[1],
            effort_channels=episode.joint_effort.shape[1],
            action_dim=episode.action.shape[1],
            image_size=(img.shape[1], img.shape[2]),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """A validated episode; build it with `Episode.from_dict` (or the constructor, then `.validate()`)."""

    images: Mapping[str, UInt8[np.ndarray, "t h w 3"]]
    ft: Float[np.ndarray, "t c_ft"]
    joint_state: Float[np.ndarray, "t j"]
    joint_effort: Float[np.ndarray, "t c_eff"]
    action: Float[np.ndarray, "t a_raw"]
    reward: Float[np.ndarray, " t"]
    is_first: Bool[np.ndarray, " t"]
    is_last: Bool[np.ndarray, " t"]
    is_terminal: Bool[np.ndarray, " t"]
    language_instruction: str
    task: str
    seed: int
    success: bool
    name: str = "?"  # how errors refer to this episode (e.g. "plug_insertion/seed=3" or "train[17]")

    @property
    def num_steps(self) -> int:
        return int(self.ft.shape[0])

    def observation_at(self, t: int) -> dict[str, Any]:
        """The raw robot observation of step t, as a live robot (or the sim) hands it to a policy:
        every camera, `ft`, `joint_state`, `joint_effort` and the `prompt`."""
        if not 0 <= t < self.num_steps:
            raise IndexError(f"episode {self.name!r}: step {t} outside [0, {self.num_steps})")
        obs: dict[str, Any] = {cam: self.images[cam][t] for cam in self.images}
        obs |= {"ft": self.ft[t], "joint_state": self.joint_state[t], "joint_effort": self.joint_effort[t]}
        return obs | {"prompt": self.language_instruction}

    # ------------------------------------------------------------------ conversion

    @classmethod
    def from_dict(
        cls, d: Mapping[str, Any], *, name: str = "?", spec: EpisodeSpec | None = None, check_finite: bool = True
    ) -> Episode:
        """Builds and validates an episode from the RLDS-nested dict described in the module docstring."""
        _require_mapping(d, "", name, ("steps", "episode_metadata"))
        steps, meta = d["steps"], d["episode_metadata"]
        _require_mapping(steps, "steps/", name, ("observation", "action", "reward", *FLAG_KEYS, "language_instruction"))
        _require_mapping(meta, "episode_metadata/", name, ("task", "seed", "success"))
        obs = steps["observation"]
        cameras = (spec or EpisodeSpec()).cameras
        _require_mapping(obs, "steps/observation/", name, (*cameras, *SENSOR_KEYS))
        lang = steps["language_instruction"]
        if isinstance(lang, bytes):
            lang = lang.decode()
        elif not isinstance(lang, str):
            # RLDS stores it per step; accept a per-step array whose entries all agree.
            values = {v.decode() if isinstance(v, bytes) else str(v) for v in np.asarray(lang).reshape(-1)}
            if len(values) != 1:
                raise EpisodeError(name, "steps/language_instruction", f"expected one instruction per episode, got {sorted(values)}")
            lang = values.pop()
        task = meta["task"].decode() if isinstance(meta["task"], bytes) else meta["task"]
        ep = cls(
            images={c: np.asarray(obs[c]) for c in cameras},
            ft=np.asarray(obs["ft"]),
            joint_state=np.asarray(obs["joint_state"]),
            joint_effort=np.asarray(obs["joint_effort"]),
            action=np.asarray(steps["action"]),
            reward=np.asarray(steps["reward"]),
            is_first=np.asarray(steps["is_first"]),
            is_last=np.asarray(steps["is_last"]),
            is_terminal=np.asarray(steps["is_terminal"]),
            language_instruction=str(lang),
            task=str(task),
            seed=int(np.asarray(meta["seed"])),
            success=bool(np.asarray(meta["success"])),
            name=name,
        )
        ep.validate(spec, check_finite=check_finite)
        return ep

    def to_dict(self) -> dict[str, Any]:
        """The RLDS-nested dict (inverse of `from_dict`)."""
        return {
            "steps": {
                "observation": {**dict(self.images), "ft": self.ft, "joint_state": self.joint_state, "joint_effort": self.joint_effort},
                "action": self.action,
                "reward": self.reward,
                "is_first": self.is_first,
                "is_last": self.is_last,
                "is_terminal": self.is_terminal,
                "language_instruction": self.language_instruction,
            },
            "episode_metadata": {"task": self.task, "seed": self.seed, "success": self.success},
        }

    # ------------------------------------------------------------------ validation

    def validate(self, spec: EpisodeSpec | None = None, *, min_steps: int = 1, check_finite: bool = True) -> Episode:
        """Checks dtypes, shapes, flags and finiteness; returns self. Raises `EpisodeError`."""
        spec = spec or EpisodeSpec(cameras=tuple(self.images))
        n = self.num_steps if self.ft.ndim >= 1 else -1
        if n < min_steps:
            raise EpisodeError(self.name, "steps", f"episode has {n} steps, fewer than the {min_steps} required")
        for cam in spec.cameras:
            if cam not in self.images:
                raise EpisodeError(self.name, f"steps/observation/{cam}", f"missing camera; expected cameras {list(spec.cameras)}, got {sorted(self.images)}")
            img = self.images[cam]
            key = f"steps/observation/{cam}"
            _check_dtype(img, np.uint8, key, self.name)
            want = (n, *(spec.image_size or img.shape[1:3]), 3)
            if img.ndim != 4 or img.shape != want:
                raise EpisodeError(self.name, key, f"expected shape uint8{list(want)} (T, H, W, RGB), got {list(img.shape)}")
        dims = {"ft": spec.ft_channels, "joint_state": spec.joint_dim, "joint_effort": spec.effort_channels}
        for key, arr in (("ft", self.ft), ("joint_state", self.joint_state), ("joint_effort", self.joint_effort)):
            _check_float_2d(arr, f"steps/observation/{key}", n, dims[key], self.name, check_finite)
        _check_float_2d(self.action, "steps/action", n, spec.action_dim, self.name, check_finite)
        _check_dtype(self.reward, np.floating, "steps/reward", self.name)
        if self.reward.shape != (n,):
            raise EpisodeError(self.name, "steps/reward", f"expected shape float32[{n}], got {list(self.reward.shape)}")
        if check_finite:
            _check_finite(self.reward[:, None], "steps/reward", self.name)
        for key in FLAG_KEYS:
            flag = getattr(self, key)
            _check_dtype(flag, np.bool_, f"steps/{key}", self.name)
            if flag.shape != (n,):
                raise EpisodeError(self.name, f"steps/{key}", f"expected shape bool[{n}], got {list(flag.shape)}")
        # RLDS: exactly the first step is_first, exactly the last step is_last; is_terminal only at the end.
        for key, at in (("is_first", 0), ("is_last", n - 1)):
            flag = getattr(self, key)
            wrong = np.flatnonzero(flag != (np.arange(n) == at))
            if wrong.size:
                raise EpisodeError(self.name, f"steps/{key}", f"must be True exactly at step {at}, wrong at step {int(wrong[0])}", int(wrong[0]))
        bad_term = np.flatnonzero(self.is_terminal[:-1])
        if bad_term.size:
            raise EpisodeError(self.name, "steps/is_terminal", "only the last step may be terminal", int(bad_term[0]))
        if not self.language_instruction:
            raise EpisodeError(self.name, "steps/language_instruction", "empty instruction")
        if not self.task:
            raise EpisodeError(self.name, "episode_metadata/task", "empty task name")
        return self


def _require_mapping(d: Any, prefix: str, name: str, keys: tuple[str, ...]) -> None:
    if not isinstance(d, Mapping):
        raise EpisodeError(name, prefix.rstrip("/") or "<episode>", f"expected a mapping, got {type(d).__name__}")
    missing = [k for k in keys if k not in d]
    if missing:
        raise EpisodeError(name, prefix + missing[0], f"missing key; expected keys {list(keys)}, got {sorted(d)}")


def _check_dtype(arr: np.ndarray, kind: Any, key: str, name: str) -> None:
    if not np.issubdtype(arr.dtype, kind):
        want = {np.uint8: "uint8", np.bool_: "bool", np.floating: "a float dtype"}.get(kind, str(kind))
        raise EpisodeError(name, key, f"expected dtype {want}, got {arr.dtype}")


def _check_float_2d(arr: np.ndarray, key: str, n: int, channels: int | None, name: str, check_finite: bool) -> None:
    _check_dtype(arr, np.floating, key, name)
    if arr.ndim != 2 or arr.shape[0] != n:
        raise EpisodeError(name, key, f"expected shape float32[{n}, C], got {list(arr.shape)}")
    if channels is not None and arr.shape[1] != channels:
        raise EpisodeError(name, key, f"expected {channels} channels, got {arr.shape[1]} (shape {list(arr.shape)})")
    if check_finite:
        _check_finite(arr, key, name)


def _check_finite(arr: np.ndarray, key: str, name: str) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        step, ch = (int(i[0]) for i in np.nonzero(bad))
        raise EpisodeError(name, key, f"non-finite value {arr[step, ch]} in channel {ch}", step)
