"""A policy wrapper that adds a known error to every arm-joint target: how much error a task tolerates.

A learned policy executes a chunk of joint-position targets open loop (`replan_interval` steps); its error
within a chunk is mostly a common offset (the chunk is one sample of the flow). `ActionNoise` imitates that
on any policy: at the first step of every period of `period` control steps it draws one offset
e ~ N(0, sigma^2) per arm joint (radians; grippers untouched) and adds it to every target of that period.
The offsets of an episode are a function of its seed alone, so two runs of the same schedule agree.

Run on the scripted expert (`psr sim eval --policy scripted --action-noise SIGMA`), the success rate as a
function of sigma is the task's error budget: next to a learned policy's held-out arm-joint RMSE in
radians (`psr eval actions` `raw.rmse`; `arm_rmse_rad` in `psr reproduce`'s results), it says whether that policy can succeed at all.

Control steps are counted by the calls `rollout` makes: one `infer` or one `observe` per step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from psr_eval.sim.robot import ARM_DOF, NUM_JOINTS, SIDES

ARM_CHANNELS: tuple[int, ...] = tuple(i * (ARM_DOF + 1) + j for i in range(len(SIDES)) for j in range(ARM_DOF))
"""The arm-joint channels of the J = 14 action layout (each side: six arm joints, then its gripper)."""


def noisy_name(base: str, sigma: float) -> str:
    """The name an evaluation gives `base` under `sigma` radians of action noise, e.g. scripted+noise5mrad."""
    return f"{base}+noise{sigma * 1e3:g}mrad"


class ActionNoise:
    """`policy` with a per-period constant N(0, sigma^2) offset on its arm-joint targets (see module doc)."""

    def __init__(self, policy: Any, sigma: float, *, period: int):
        if not (np.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"action noise sigma must be a finite number >= 0 radians, got {sigma}")
        if period < 1:
            raise ValueError(f"action noise period must be >= 1 control steps, got {period}")
        self.policy, self.sigma, self.period = policy, float(sigma), int(period)
        self.name = noisy_name(getattr(policy, "name", type(policy).__name__), self.sigma)
        self._seed: int | None = None
        self._step = 0  # control steps run so far in this episode

    def reset(self, episode: Any) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(episode)
        self._seed, self._step = int(episode.seed), 0

    def offset(self, step: int) -> np.ndarray:
        """float64[J]: the offset of control step `step` (that of its period; a function of seed and period)."""
        if self._seed is None:
            raise RuntimeError("ActionNoise: reset(episode) must come first (the offsets follow the episode seed)")
        out = np.zeros(NUM_JOINTS)
        rng = np.random.default_rng([self._seed, 7, step // self.period])
        out[list(ARM_CHANNELS)] = rng.normal(0.0, self.sigma, len(ARM_CHANNELS))
        return out

    def infer(self, observation: dict[str, Any]) -> dict[str, Any]:
        result = dict(self.policy.infer(observation))
        chunk = np.asarray(result["actions"], np.float64)
        if chunk.ndim != 2 or chunk.shape[1] != NUM_JOINTS:
            raise ValueError(f"ActionNoise: 'actions' must have shape (k, {NUM_JOINTS}), got {chunk.shape}")
        # The chunk's action i runs at control step self._step + i (if it runs at all).
        offsets = np.stack([self.offset(self._step + i) for i in range(len(chunk))])
        self._step += 1  # the first action runs now; observe() counts each queued one that follows
        result["actions"] = (chunk + offsets).astype(np.float32)
        return result

    def observe(self, observation: dict[str, Any]) -> None:
        self._step += 1
        if hasattr(self.policy, "observe"):
            self.policy.observe(observation)
