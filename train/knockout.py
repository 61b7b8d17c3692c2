"""Sensor knockout: a learned policy's named input streams stuck at their values at the episode's first step.

The question it answers is what a policy's touch (or vision) input is worth: run the same policy on the same
episodes once as trained and once with the stream knocked out, and compare the success rates. A knocked-out
stream is not zeroed or dropped (both are inputs the model never saw, off the training distribution in an
arbitrary direction); it is a sensor that died at the start of the episode: every later observation carries
the value that stream had at the episode's FIRST step, before any contact, so the policy still receives a
plausible, in-distribution reading that tells it nothing about what happened since. The streams:

    ft        observation["ft"]            both wrist F/T sensors (their zero-bias, pre-contact reading)
    effort    observation["joint_effort"]  the joint efforts (the arm's load at the start pose)
    images    every camera                 each camera's first frame

Everything else (the joint state, the prompt, the other streams and the policy's own history of them)
passes unchanged. "All touch" is `TOUCH` = (effort, ft): in PSR-VLA these are the two force streams whose
history the encoder fuses (Eq. (2)) and injects (Eq. (3)); knocking both out leaves position and vision only.

`Knockout` is the transform (one episode's latched first values; `reset()` at every episode start); it is
shared by `KnockoutPolicy` (any openpi-style policy, used by `psr sim eval --knockout`) and `psr serve
--knockout` (one `Knockout` per connection; the first frame after a connection or a reset latches). No model
code here: plain numpy, so any policy and any caller can use it.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from openpi_bridge.errors import ConfigError

SENSOR_STREAMS: Mapping[str, tuple[str, ...]] = {"effort": ("joint_effort",), "ft": ("ft",)}
"""Knockout stream -> the observation keys it replaces (images: the cameras, given per caller)."""
STREAMS: tuple[str, ...] = ("effort", "ft", "images")  # every stream `--knockout` can name, sorted
TOUCH: tuple[str, ...] = ("effort", "ft")  # all touch: what "the same policy without touch" knocks out


def parse_knockout(value: str | Iterable[str] | None) -> tuple[str, ...]:
    """`--knockout`'s value (a comma list such as "ft,effort", or the names) -> the distinct streams, sorted;
    None or "" -> () (off). ConfigError (one line, exit 2) names an unknown stream."""
    if value is None:
        return ()
    names = value.split(",") if isinstance(value, str) else list(value)
    names = [n.strip() for n in names if n.strip()]
    unknown = [n for n in names if n not in STREAMS]
    if unknown:
        raise ConfigError(f"--knockout: unknown input {', '.join(map(repr, unknown))}; expected a comma list of "
                          f"{', '.join(STREAMS)}")
    return tuple(sorted(set(names)))


def add_knockout_flag(parser: argparse.ArgumentParser, note: str = "") -> None:
    """`--knockout ft|effort|images[,...]` (default: none), the one spelling of this option in every command.
    The value is checked by `parse_knockout` where the command starts, so a wrong name is one error line."""
    parser.add_argument("--knockout", default=None, metavar="ft|effort|images[,...]",
                        help="replace these inputs at inference by their values at the episode's first step (a "
                             f"sensor stuck at its pre-contact reading; images: the first frame){note} (default: none)")


def knockout_name(base: str, streams: Sequence[str]) -> str:
    """The name an evaluation gives `base` with `streams` knocked out, e.g. psr_vla+knockout=effort,ft."""
    return f"{base}+knockout={','.join(streams)}" if streams else base


class Knockout:
    """One episode's knocked-out streams (module docstring): `__call__(observation)` returns the observation
    with every key of `streams` replaced by its value in the first observation since `reset()` that held it
    (so a partial frame, e.g. sensors without cameras, latches only what it holds). `cameras`: the image keys
    `images` stands for."""

    def __init__(self, streams: str | Iterable[str], cameras: Sequence[str]):
        self.streams = parse_knockout(streams)
        self.keys: tuple[str, ...] = tuple(
            key for s in self.streams for key in (tuple(cameras) if s == "images" else SENSOR_STREAMS[s]))
        self._first: dict[str, np.ndarray] = {}

    def reset(self) -> None:
        """A new episode: its first observation latches the values again."""
        self._first = {}

    def __call__(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        out = dict(observation)
        for key in self.keys:
            if key not in observation:
                continue
            if key not in self._first:
                first = np.array(observation[key], copy=True)
                first.flags.writeable = False  # every later step shares it: nobody may change it in place
                self._first[key] = first
            elif np.shape(observation[key]) != self._first[key].shape:
                raise ValueError(f"knockout: observation[{key!r}] has shape {np.shape(observation[key])}, its first "
                                 f"value in this episode {self._first[key].shape}")
            out[key] = self._first[key]
        return out


class KnockoutPolicy:
    """`policy` (openpi-style `infer(observation) -> {"actions": chunk}`, optional `observe`, `reset(episode)`,
    `fork()`) fed through a `Knockout`: every observation it is given, by `infer` or `observe`, has the knocked-out
    streams at the episode's first values; `reset(episode)` starts the episode (the evaluator calls it first)."""

    def __init__(self, policy: Any, streams: str | Iterable[str], cameras: Sequence[str]):
        self.policy, self.knockout = policy, Knockout(streams, cameras)
        self.cameras = tuple(cameras)
        self.name = knockout_name(getattr(policy, "name", type(policy).__name__), self.knockout.streams)
        self.action_space = getattr(policy, "action_space", "joint")

    def reset(self, episode: Any = None) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(episode)
        self.knockout.reset()

    def fork(self) -> KnockoutPolicy:
        """The same knockout around the wrapped policy's fork (its own history and noise counter), if it has one."""
        inner = self.policy.fork() if hasattr(self.policy, "fork") else self.policy
        return KnockoutPolicy(inner, self.knockout.streams, self.cameras)

    def infer(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        return self.policy.infer(self.knockout(observation))

    def observe(self, observation: Mapping[str, Any]) -> None:
        stuck = self.knockout(observation)  # latches even if the policy keeps no history
        if hasattr(self.policy, "observe"):
            self.policy.observe(stuck)
