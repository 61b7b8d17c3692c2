"""A policy wrapper that adds a known error to every arm target: how much error a task tolerates.

A learned policy executes a chunk of joint-position targets open loop (`replan_interval` steps); its error
within a chunk is mostly a common offset (the chunk is one sample of the flow). `ActionNoise` imitates that
on any policy: at the first step of every period of `period` control steps it draws one offset
e ~ N(0, sigma^2) per arm channel and adds it to every action of that period (grippers untouched). The arm
channels and the unit of sigma follow the policy's action space (`psr_eval.sim.cartesian`): `joint`, the 12
arm joints, radians; `tcp_delta`, the 6 tool-tip position channels, metres (so the TCP target of a one-step
policy such as the expert is off by e for the period). The offsets of an episode are a function of its seed
alone, so two runs of the same schedule agree.

The same wrapper injects DART noise into `psr sim generate --inject-noise` (`psr_eval.sim.generate`): there
the executed actions are noisy and `clean_actions` keeps what the wrapped policy asked for, the labels.

Run on the scripted expert (`psr sim eval --policy scripted --action-noise SIGMA`), the success rate as a
function of sigma is the task's error budget: next to a learned policy's held-out arm-joint RMSE in
radians (`psr eval actions` `raw.rmse`; `arm_rmse_rad` in `psr reproduce`'s results), it says whether that policy can succeed at all.

Control steps are counted by the calls `rollout` makes: one `infer` or one `observe` per step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from psr_eval.sim.cartesian import TCP_DELTA_CHANNELS, check_action_space
from psr_eval.sim.robot import ARM_DOF, NUM_JOINTS, SIDES

ARM_CHANNELS: tuple[int, ...] = tuple(i * (ARM_DOF + 1) + j for i in range(len(SIDES)) for j in range(ARM_DOF))
"""The arm-joint channels of the J = 14 action layout (each side: six arm joints, then its gripper)."""


NOISE_CHANNELS: dict[str, tuple[int, ...]] = {"joint": ARM_CHANNELS, "tcp_delta": TCP_DELTA_CHANNELS}
"""The channels `ActionNoise` perturbs in each action space."""
NOISE_UNITS: dict[str, str] = {"joint": "rad", "tcp_delta": "m"}


def noisy_name(base: str, sigma: float, action_space: str = "joint") -> str:
    """The name an evaluation gives `base` under `sigma` of action noise: scripted+noise5mrad (joint, sigma in
    radians), scripted+noise0.5mm (tcp_delta, sigma in metres)."""
    milli = {"joint": "mrad", "tcp_delta": "mm"}[check_action_space(action_space)]
    return f"{base}+noise{sigma * 1e3:g}{milli}"


class ActionNoise:
    """`policy` with a per-period constant N(0, sigma^2) offset on its arm channels (see module doc)."""

    def __init__(self, policy: Any, sigma: float, *, period: int):
        self.action_space = check_action_space(getattr(policy, "action_space", "joint"), "policy.action_space")
        unit = NOISE_UNITS[self.action_space]
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"action noise sigma must be a finite number >= 0 ({unit}), got {sigma}")
        if period < 1:
            raise ValueError(f"action noise period must be >= 1 control steps, got {period}")
        self.policy, self.sigma, self.period = policy, float(sigma), int(period)
        self.channels = list(NOISE_CHANNELS[self.action_space])
        self.name = noisy_name(getattr(policy, "name", type(policy).__name__), self.sigma, self.action_space)
        self._seed: int | None = None
        self._step = 0  # control steps run so far in this episode
        self.clean_actions: list[np.ndarray] = []  # this episode's chunks as the policy returned them

    def reset(self, episode: Any) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(episode)
        self._seed, self._step, self.clean_actions = int(episode.seed), 0, []

    def offset(self, step: int) -> np.ndarray:
        """float64[J]: the offset of control step `step` (that of its period; a function of seed and period)."""
        if self._seed is None:
            raise RuntimeError("ActionNoise: reset(episode) must come first (the offsets follow the episode seed)")
        out = np.zeros(NUM_JOINTS)
        rng = np.random.default_rng([self._seed, 7, step // self.period])
        out[self.channels] = rng.normal(0.0, self.sigma, len(self.channels))
        return out

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        result = dict(self.policy.infer(observation))
        chunk = np.asarray(result["actions"], np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != NUM_JOINTS:
            raise ValueError(f"ActionNoise: 'actions' must have shape (k, {NUM_JOINTS}), got {chunk.shape}")
        self.clean_actions.append(chunk.astype(np.float32))
        # The chunk's action i runs at control step self._step + i (if it runs at all).
        offsets = np.stack([self.offset(self._step + i) for i in range(len(chunk))])
        self._step += 1  # the first action runs now; observe() counts each queued one that follows
        result["actions"] = (chunk + offsets).astype(np.float32)
        return result

    def observe(self, observation: dict[str, Any]) -> None:
        self._step += 1
        if hasattr(self.policy, "observe"):
            self.policy.observe(observation)
