"""Resampling an episode's streams to the training rate (paper: 30 Hz, so that h = 12 frames is 0.4 s).

Target frame j is at time t_0 + j / fps for j = 0 .. floor((t_end - t_0) fps), t_0 / t_end the first /
last source timestamps. Two rules:

    continuous streams (F/T, joint state, joint effort)   linear interpolation between the two source
                                                          frames around the target time
    images and actions (and rewards)                      the nearest previous source frame (a command or
                                                          a camera frame holds until the next one)

A target time within `TOLERANCE_S` of a source timestamp is that source frame exactly (LeRobot stores
timestamps as float32, so 1/15 s is 0.0666667). At the source rate itself resampling is the identity.

Shape letters: s source frames, t target frames.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from jaxtyping import Float, Int

TOLERANCE_S = 1e-4
"""Timestamps this close are the same instant (LeRobot's default `tolerance_s`)."""


@dataclasses.dataclass(frozen=True)
class Resampler:
    """Index arrays mapping source frames to target frames for one episode."""

    previous: Int[np.ndarray, " t"]  # nearest previous source frame of each target frame
    lower: Int[np.ndarray, " t"]  # linear interpolation: x[lower] + frac (x[lower + 1] - x[lower])
    frac: Float[np.ndarray, " t"]
    times: Float[np.ndarray, " t"]  # target timestamps (seconds)

    @property
    def num_frames(self) -> int:
        return int(self.times.shape[0])

    @classmethod
    def build(cls, timestamps: Float[np.ndarray, " s"], fps: float) -> Resampler:
        ts = np.asarray(timestamps, np.float64)
        if ts.ndim != 1 or ts.shape[0] < 1:
            raise ValueError(f"expected timestamps float[S >= 1], got shape {list(ts.shape)}")
        steps = np.flatnonzero(np.diff(ts) <= 0)
        if steps.size:
            raise NonMonotonic(int(steps[0]) + 1)
        n = int(np.floor((ts[-1] - ts[0]) * fps + TOLERANCE_S * fps)) + 1
        times = ts[0] + np.arange(n) / fps
        previous = np.clip(np.searchsorted(ts, times + TOLERANCE_S, side="right") - 1, 0, ts.shape[0] - 1)
        if ts.shape[0] == 1:
            return cls(previous, np.zeros(n, np.int64), np.zeros(n), times)
        lower = np.minimum(previous, ts.shape[0] - 2)
        frac = (times - ts[lower]) / (ts[lower + 1] - ts[lower])
        frac = np.where(np.abs(times - ts[lower]) <= TOLERANCE_S, 0.0, frac)
        frac = np.where(np.abs(times - ts[lower + 1]) <= TOLERANCE_S, 1.0, frac)
        return cls(previous, lower, np.clip(frac, 0.0, 1.0), times)

    def hold(self, x: np.ndarray) -> np.ndarray:
        """Nearest previous frame (images, actions)."""
        return np.asarray(x)[self.previous]

    def linear(self, x: Float[np.ndarray, "s ..."]) -> Float[np.ndarray, "t ..."]:
        """Linear interpolation (continuous streams); exact at frames that coincide with source frames."""
        x = np.asarray(x)
        if x.shape[0] == 1:
            return np.repeat(x, self.num_frames, axis=0)
        f = self.frac.reshape(-1, *([1] * (x.ndim - 1)))
        lo, hi = x[self.lower].astype(np.float64), x[self.lower + 1].astype(np.float64)
        out = np.where(f == 0.0, lo, np.where(f == 1.0, hi, lo + f * (hi - lo)))
        return out.astype(x.dtype)


class NonMonotonic(ValueError):
    """Source timestamps that do not increase; `step` is the first offending source frame."""

    def __init__(self, step: int):
        self.step = step
        super().__init__(f"timestamps must increase strictly; step {step} is not after step {step - 1}")
