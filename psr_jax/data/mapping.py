"""The import mapping file: which keys of a foreign dataset become which of our streams (docs/data_import.md).

    {
      "task": "peg_insertion",                        # our task name (norm stats are per task)
      "fps": 20,                                      # source rate; RLDS needs it, LeRobot reads meta/info.json
      "language": {"key": "language_instruction"},    # or {"lerobot_task": true}, or {"text": "insert the peg"}
      "cameras": {"base_0_rgb": "steps/observation/image"},   # target camera -> source key; others are masked
      "ft": [{"key": "observation/force", "reduce": "mean", "axis": 0}],
      "joint_state": ["observation/state"],
      "joint_effort": [],                             # absent or []: the stream is missing (masked)
      "action": [{"key": "action", "channels": [0, 1, 2, 3]}],
      "delta_action_mask": [true, true, true, false],  # optional: openpi's delta actions (absent: absolute)
      "action_space": "joint",                         # optional: "joint" (default) or "tcp_delta"
      "input_channel_masks": {"ft": [true, ...]}       # optional: inputs to mask (the task's channel config)
    }

`delta_action_mask` (bool per action channel, shorter: the rest False) says which action channels are
learned relative to the joint state the chunk starts from (channel c relative to joint_state channel c,
so True needs c < the joint-state channel count; `psr_jax.data.delta_actions`); the dataset records it
and training uses it unless `--set data.delta_action_mask=...` overrides it. `input_channel_masks` holds
per stream (ft, joint_state, joint_effort) one bool per channel after mapping (False: masked as an input).

A stream is a list of sources concatenated in order along the channel axis. A source is a key, or
{"key", "reduce", "axis", "channels"}: `reduce` ("mean", "last" or "max_abs", the value of largest
magnitude with its sign) collapses `axis` of the per-step value (e.g. Open-X's 50 force samples per step,
per-step shape [50, 6], axis 0), then `channels` picks indices of the last axis. After that every
per-step value must be a vector (or a scalar, one channel).

Keys are the source's own names: LeRobot feature names ("observation.state", "observation.images.top"),
RLDS paths inside a step ("observation/force", "action") or, for per-episode values, "episode_metadata/...".
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from psr_jax.data.schema import CAMERAS

STREAMS: tuple[str, ...] = ("ft", "joint_state", "joint_effort", "action")
"""Target vector streams, in `Episode`'s names ("action" is `steps/action`)."""
REQUIRED_STREAMS: tuple[str, ...] = ("joint_state", "action")
REDUCTIONS: tuple[str, ...] = ("mean", "last", "max_abs")
_TOP_KEYS = {"task", "fps", "language", "cameras", "success", "delta_action_mask", "action_space",
             "input_channel_masks", *STREAMS}


class MappingError(ValueError):
    """A mapping file that cannot be used; the message names the file and the entry."""


@dataclasses.dataclass(frozen=True)
class Source:
    """One source key of a stream and how to turn its per-step value into channels."""

    key: str
    reduce: str | None = None
    axis: int = 0
    channels: tuple[int, ...] | None = None

    def apply(self, x: np.ndarray) -> np.ndarray:
        """float[T, ...] per-step values -> float[T, C] (raises ValueError with the reason)."""
        x = np.asarray(x)
        if not np.issubdtype(x.dtype, np.number) and x.dtype != np.bool_:
            raise ValueError(f"expected numbers, got dtype {x.dtype}")
        x = x.astype(np.float32)
        if self.reduce is not None:
            if x.ndim < 2:
                raise ValueError(f"per-step shape {list(x.shape[1:])} has no axis {self.axis} to reduce")
            ax = self.axis + 1 if self.axis >= 0 else x.ndim + self.axis
            if not 1 <= ax < x.ndim:
                raise ValueError(f"per-step shape {list(x.shape[1:])} has no axis {self.axis} to reduce")
            if self.reduce == "mean":
                x = x.mean(axis=ax)
            elif self.reduce == "last":
                x = np.take(x, -1, axis=ax)
            else:  # max_abs: the value of largest magnitude, sign kept
                idx = np.expand_dims(np.argmax(np.abs(x), axis=ax), ax)
                x = np.take_along_axis(x, idx, axis=ax).squeeze(ax)
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2:
            raise ValueError(f"per-step shape {list(x.shape[1:])} is not a vector: the mapping needs a 'reduce' "
                             "over the extra axis (or 'channels' of a vector)")
        if self.channels is not None:
            bad = [c for c in self.channels if not -x.shape[1] <= c < x.shape[1]]
            if bad:
                raise ValueError(f"channels {bad} outside the {x.shape[1]} channels of the per-step value")
            x = x[:, list(self.channels)]
        return x.astype(np.float32)


@dataclasses.dataclass(frozen=True)
class ImportMapping:
    task: str
    cameras: Mapping[str, str]  # our camera -> source key
    streams: Mapping[str, tuple[Source, ...]]  # our stream -> sources (empty: the stream is missing)
    language_key: str | None = None
    language_text: str | None = None
    lerobot_task: bool = False
    fps: float | None = None
    success: bool = True
    delta_action_mask: tuple[bool, ...] = ()  # () / all False: absolute targets
    action_space: str = "joint"
    input_channel_masks: Mapping[str, tuple[bool, ...]] | None = None  # stream -> bool per channel

    def source_keys(self) -> list[str]:
        keys = list(self.cameras.values()) + [s.key for v in self.streams.values() for s in v]
        return keys + ([self.language_key] if self.language_key else [])

    @classmethod
    def from_dict(cls, d: Any, *, source: str = "<mapping>") -> ImportMapping:
        def bad(where: str, msg: str) -> MappingError:
            return MappingError(f"{source}: {where}: {msg}")

        if not isinstance(d, Mapping):
            raise bad("top level", f"expected an object, got {type(d).__name__}")
        unknown = sorted(set(d) - _TOP_KEYS)
        if unknown:
            raise bad("top level", f"unknown entries {unknown}; expected some of {sorted(_TOP_KEYS)}")
        task = d.get("task")
        if not isinstance(task, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", task):
            raise bad("task", f"expected a task name ([A-Za-z0-9_.-], used as a directory name), got {task!r}")
        fps = d.get("fps")
        if fps is not None and (not isinstance(fps, int | float) or isinstance(fps, bool) or fps <= 0):
            raise bad("fps", f"expected a positive number, got {fps!r}")
        cams = d.get("cameras", {})
        if not isinstance(cams, Mapping) or not all(isinstance(v, str) for v in cams.values()):
            raise bad("cameras", "expected an object {camera: source key}")
        unknown_cams = sorted(set(cams) - set(CAMERAS))
        if unknown_cams:
            raise bad("cameras", f"unknown cameras {unknown_cams}; pi0.5's cameras are {list(CAMERAS)}")
        if not cams:
            raise bad("cameras", f"map at least one of {list(CAMERAS)}")
        streams = {}
        for name in STREAMS:
            entries = d.get(name, [])
            if isinstance(entries, str | Mapping):
                entries = [entries]
            if not isinstance(entries, list):
                raise bad(name, f"expected a list of sources, got {type(entries).__name__}")
            streams[name] = tuple(_source(e, f"{name}[{i}]", bad) for i, e in enumerate(entries))
            if name in REQUIRED_STREAMS and not streams[name]:
                raise bad(name, "required: map at least one source key")
        lang = d.get("language", {"lerobot_task": True})
        if not isinstance(lang, Mapping) or len(lang) != 1 or next(iter(lang)) not in ("key", "text", "lerobot_task"):
            raise bad("language", f'expected {{"key": K}}, {{"text": S}} or {{"lerobot_task": true}}, got {lang!r}')
        success = d.get("success", True)
        if not isinstance(success, bool):
            raise bad("success", f"expected true or false, got {success!r}")
        delta = d.get("delta_action_mask", [])
        if not isinstance(delta, list) or not all(isinstance(b, bool) for b in delta):
            raise bad("delta_action_mask", f"expected a list of true/false, one per action channel, got {delta!r}")
        space = d.get("action_space", "joint")
        if space not in ("joint", "tcp_delta"):
            raise bad("action_space", f"expected 'joint' or 'tcp_delta', got {space!r}")
        masks = d.get("input_channel_masks")
        if masks is not None:
            if not isinstance(masks, Mapping) or not set(masks) <= {"ft", "joint_state", "joint_effort"} or not all(
                    isinstance(m, list) and all(isinstance(b, bool) for b in m) for m in masks.values()):
                raise bad("input_channel_masks", "expected {stream: [true/false per channel]} for streams among "
                          f"ft, joint_state, joint_effort, got {masks!r}")
            masks = {k: tuple(v) for k, v in masks.items()}
        return cls(task=task, cameras=dict(cams), streams=streams, fps=None if fps is None else float(fps),
                   language_key=lang.get("key"), language_text=lang.get("text"),
                   lerobot_task=bool(lang.get("lerobot_task", False)), success=success,
                   delta_action_mask=tuple(delta), action_space=space, input_channel_masks=masks)


def _source(e: Any, where: str, bad: Any) -> Source:
    if isinstance(e, str):
        return Source(key=e)
    if not isinstance(e, Mapping) or not isinstance(e.get("key"), str):
        raise bad(where, f'expected a key or {{"key": K, "reduce"?, "axis"?, "channels"?}}, got {e!r}')
    unknown = sorted(set(e) - {"key", "reduce", "axis", "channels"})
    if unknown:
        raise bad(where, f"unknown entries {unknown}")
    reduce = e.get("reduce")
    if reduce is not None and reduce not in REDUCTIONS:
        raise bad(where, f"reduce must be one of {list(REDUCTIONS)}, got {reduce!r}")
    axis = e.get("axis", 0)
    if not isinstance(axis, int) or isinstance(axis, bool):
        raise bad(where, f"axis must be an integer, got {axis!r}")
    channels = e.get("channels")
    if channels is not None and (not isinstance(channels, list) or not all(isinstance(c, int) and not isinstance(c, bool) for c in channels) or not channels):
        raise bad(where, f"channels must be a non-empty list of integers, got {channels!r}")
    return Source(key=e["key"], reduce=reduce, axis=axis, channels=None if channels is None else tuple(channels))


def load_mapping(path: str | os.PathLike) -> ImportMapping:
    p = pathlib.Path(path)
    if not p.is_file():
        raise MappingError(f"mapping file not found: {p}")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise MappingError(f"{p}: not valid JSON ({e})") from None
    return ImportMapping.from_dict(d, source=str(p))
