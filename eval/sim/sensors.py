"""Sensor noise: a per-episode bias plus white noise on F/T, joint effort and joint state.

Real wrist F/T sensors drift between calibrations (the paper zero-bias calibrates before use, without
gravity compensation), motor-current effort estimates carry offsets and ripple, and encoders quantize.
The bias is drawn once per episode from the episode's sensor stream, the white noise every step, so
an observation is a deterministic function of (seed, actions).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from psr_eval.sim.robot import ARM_DOF, NUM_FT, NUM_JOINTS


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """Standard deviations (SI units); set everything to 0 for noiseless readings."""

    ft_force_std: float = 0.08  # N, white
    ft_torque_std: float = 0.003  # N m, white
    ft_force_bias: float = 0.5  # N, per-episode offset
    ft_torque_bias: float = 0.02  # N m
    effort_std: float = 0.05  # N m (arm joints) or N (grippers), white
    effort_bias: float = 0.1
    joint_std: float = 2e-4  # rad (arm joints) or m x 0.01 (grippers), white

    def scales(self) -> dict[str, np.ndarray]:
        """Per-channel std of white noise and bias, keyed by observation name."""
        ft_white = np.tile(np.r_[np.full(3, self.ft_force_std), np.full(3, self.ft_torque_std)], 2)
        ft_bias = np.tile(np.r_[np.full(3, self.ft_force_bias), np.full(3, self.ft_torque_bias)], 2)
        joint = np.tile(np.r_[np.full(ARM_DOF, self.joint_std), 0.01 * self.joint_std], 2)
        assert ft_white.shape == (NUM_FT,) and joint.shape == (NUM_JOINTS,)
        return {
            "ft_white": ft_white,
            "ft_bias": ft_bias,
            "effort_white": np.full(NUM_JOINTS, self.effort_std),
            "effort_bias": np.full(NUM_JOINTS, self.effort_bias),
            "joint_white": joint,
        }


class NoisySensors:
    """Applies `SensorNoise` for one episode (bias fixed at construction)."""

    def __init__(self, noise: SensorNoise, rng: np.random.Generator):
        self.rng = rng
        self.s = noise.scales()
        self.ft_bias = rng.normal(0.0, 1.0, NUM_FT) * self.s["ft_bias"]
        self.effort_bias = rng.normal(0.0, 1.0, NUM_JOINTS) * self.s["effort_bias"]

    def ft(self, true_ft: np.ndarray) -> np.ndarray:
        return (true_ft + self.ft_bias + self.rng.normal(0.0, 1.0, NUM_FT) * self.s["ft_white"]).astype(np.float32)

    def effort(self, true_effort: np.ndarray) -> np.ndarray:
        white = self.rng.normal(0.0, 1.0, NUM_JOINTS) * self.s["effort_white"]
        return (true_effort + self.effort_bias + white).astype(np.float32)

    def joint_state(self, true_q: np.ndarray) -> np.ndarray:
        return (true_q + self.rng.normal(0.0, 1.0, NUM_JOINTS) * self.s["joint_white"]).astype(np.float32)
