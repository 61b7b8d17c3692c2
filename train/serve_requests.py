"""What a `psr serve` request may hold, checked before anything touches the policy.

A request is one msgpack map (the openpi client's observation dict). Keys:

    <camera>        uint8[H, W, 3] for every camera the policy reads (any H, W; resized with padding
                    to the model's resolution, as in training)
    prompt          str, the language instruction
    ft, joint_state, joint_effort
                    float[C] each: ONE sensor frame (ring-buffer mode: the server keeps the last h frames
                    of this connection), or float[n, C] each with 1 <= n <= h and the same n: the WHOLE
                    history, oldest first (n < h: the episode started n frames ago; the missing frames are
                    masked as in training)
    observe_only    true: buffer this frame and return no chunk (sensor keys only; one frame)
    reset           true: start a new episode (empty history) before handling the rest, if any
    task            str, one of the policy's tasks (a multi-task policy): whose norm stats this connection
                    uses from now on; a change of task starts a new episode (default: the policy's task)

`check_request` returns a `Request` or raises `BadRequest` whose message names the field with what was
expected and what came. The channel counts C come from the policy's norm stats, h from its window.

Shape letters: h history, n frames sent, C channels, J robot joints, H W image height and width.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np
from psr_train.policy import SENSOR_FIELDS, PSRPolicy

from psr_jax.data.normalization import NORM_KEYS

CONTROL_KEYS: tuple[str, str] = ("observe_only", "reset")
TASK_KEY = "task"


class BadRequest(ValueError):
    """A request the server answers with an error message (the connection stays open)."""


@dataclasses.dataclass(frozen=True)
class Request:
    """A checked request. `kind`: "reset" (nothing else to do), "observe" (buffer one frame) or "infer".
    `history`: for "infer", whether the sensor keys carry one frame or the whole history."""

    kind: Literal["reset", "observe", "infer"]
    reset: bool
    history: Literal["frame", "whole"] | None
    observation: dict[str, Any]  # cameras, prompt and sensor arrays (sensors as float32)
    task: str | None = None  # the request's task (None: the connection's current one)


@dataclasses.dataclass(frozen=True)
class RequestSpec:
    """The observation a policy takes: cameras, sensor channels, history length."""

    cameras: tuple[str, ...]
    channels: Mapping[str, int]  # sensor field -> C
    history: int  # h
    tasks: tuple[str, ...] = ()  # the policy's tasks (norm stats), for the "task" key

    @classmethod
    def for_policy(cls, policy: PSRPolicy) -> RequestSpec:
        stats = policy.normalizer.task_stats(policy.task)
        return cls(cameras=tuple(policy.window_config.cameras),
                   channels={f: stats[NORM_KEYS[f]].num_channels for f in SENSOR_FIELDS},
                   history=policy.window_config.history, tasks=tuple(sorted(policy.normalizer.stats)))

    @property
    def keys(self) -> tuple[str, ...]:
        return (*self.cameras, "prompt", *SENSOR_FIELDS, *CONTROL_KEYS, TASK_KEY)

    def metadata(self) -> dict[str, Any]:
        """The observation part of the metadata sent on connect."""
        h = self.history
        spec: dict[str, Any] = {cam: {"dtype": "uint8", "shape": ["H", "W", 3]} for cam in self.cameras}
        spec["prompt"] = {"dtype": "str"}
        for field, c in self.channels.items():
            spec[field] = {"dtype": "float32", "shape": [c], "history_shape": [h, c]}
        return {
            "observation": spec,
            "history": h,
            "history_modes": {
                "whole": f"sensor keys as float[n, C], 1 <= n <= {h}, oldest first; frames before the episode start "
                         "are masked",
                "ring_buffer": f"sensor keys as float[C]; the server keeps this connection's last {h} frames; "
                               "{'observe_only': True} buffers a frame without inference; {'reset': True} or a "
                               "reconnect starts a new episode",
            },
            "control_keys": list(CONTROL_KEYS),
            "tasks": list(self.tasks),
        }


def _describe(x: Any) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype.name}{list(x.shape)}"
    if isinstance(x, np.generic):
        return f"numpy {x.dtype.name} scalar"
    return type(x).__name__


def _flag(request: Mapping[str, Any], key: str) -> bool:
    value = request.get(key, False)
    if not isinstance(value, (bool, np.bool_)):
        raise BadRequest(f"{key!r}: expected bool, got {_describe(value)}")
    return bool(value)


def _finite(field: str, x: np.ndarray) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        raise BadRequest(f"observation[{field!r}]: expected finite values, got {int(bad.sum())} NaN/Inf of {x.size} "
                         f"(first at index {tuple(int(i) for i in np.argwhere(bad)[0])})")


def _sensor(spec: RequestSpec, field: str, x: Any) -> np.ndarray:
    c, h = spec.channels[field], spec.history
    expected = f"float32[{c}] (one frame) or float32[n, {c}] with 1 <= n <= {h} (whole history)"
    if not isinstance(x, np.ndarray) or x.dtype.kind != "f":
        raise BadRequest(f"observation[{field!r}]: expected {expected}, got {_describe(x)}")
    if not ((x.ndim == 1 and x.shape[0] == c) or (x.ndim == 2 and 1 <= x.shape[0] <= h and x.shape[1] == c)):
        raise BadRequest(f"observation[{field!r}]: expected {expected}, got {_describe(x)}")
    _finite(field, x)
    return np.asarray(x, np.float32)


def _camera(cam: str, x: Any) -> np.ndarray:
    if not isinstance(x, np.ndarray) or x.dtype != np.uint8 or x.ndim != 3 or x.shape[2] != 3 or min(x.shape) < 1:
        raise BadRequest(f"observation[{cam!r}]: expected uint8[H, W, 3], got {_describe(x)}")
    return x


def check_request(spec: RequestSpec, request: Any) -> Request:
    """The checked request, or BadRequest naming the first problem (field, expected, got)."""
    if not isinstance(request, Mapping):
        raise BadRequest(f"expected a map (the observation dict), got {_describe(request)}")
    unknown = sorted(str(k) for k in request if k not in spec.keys)
    if unknown:
        raise BadRequest(f"unknown keys {unknown}; expected keys are {list(spec.keys)}")
    reset, observe_only = _flag(request, "reset"), _flag(request, "observe_only")
    task = request.get(TASK_KEY)
    if task is not None and (not isinstance(task, str) or task not in spec.tasks):
        got = repr(task) if isinstance(task, str) else _describe(task)
        raise BadRequest(f"observation['task']: expected one of the policy's tasks {list(spec.tasks)}, got {got}")
    rest = {k: v for k, v in request.items() if k not in CONTROL_KEYS and k != TASK_KEY}
    if (reset or task is not None) and not rest:
        if observe_only:
            raise BadRequest("'observe_only' needs a sensor frame (ft, joint_state, joint_effort)")
        return Request("reset", reset, None, {}, task)

    missing = [f for f in SENSOR_FIELDS if f not in rest]
    if not observe_only:
        missing = [c for c in spec.cameras if c not in rest] + (["prompt"] if "prompt" not in rest else []) + missing
    if missing:
        what = "an observe_only frame" if observe_only else "an inference request"
        raise BadRequest(f"missing keys {missing} ({what} needs them); got {sorted(rest)}")

    obs: dict[str, Any] = {}
    for cam in spec.cameras:
        if cam in rest:
            obs[cam] = _camera(cam, rest[cam])
    if "prompt" in rest:
        if not isinstance(rest["prompt"], str) or not rest["prompt"].strip():
            raise BadRequest(f"observation['prompt']: expected a non-empty str, got {_describe(rest['prompt'])}")
        obs["prompt"] = rest["prompt"]
    for field in SENSOR_FIELDS:
        obs[field] = _sensor(spec, field, rest[field])
    frames = {f: (obs[f].shape[0] if obs[f].ndim == 2 else None) for f in SENSOR_FIELDS}
    if len(set(frames.values())) != 1:
        got = ", ".join(f"{f} {_describe(obs[f])}" for f in SENSOR_FIELDS)
        raise BadRequest(f"observation: the sensor keys must all be one frame float[C] or all the same n frames "
                         f"float[n, C]; got {got}")
    whole = frames["ft"] is not None
    if observe_only:
        if whole:
            raise BadRequest(f"'observe_only' buffers ONE frame: expected ft float32[{spec.channels['ft']}], "
                             f"got {_describe(obs['ft'])}")
        return Request("observe", reset, "frame", obs, task)
    return Request("infer", reset, "whole" if whole else "frame", obs, task)
