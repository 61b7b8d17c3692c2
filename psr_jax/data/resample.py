"""Resampling an episode's streams to the training rate (paper: 30 Hz, so that h = 12 frames is 0.4 s).

Target frame j is at time t_0 + j / fps for j = 0 .. floor((t_end - t_0) fps), t_0 / t_end the first /
last source timestamps. Three rules:

    joint state                       linear interpolation between the two source frames around the
                                      target time (`linear`)
    F/T and joint effort              `average`: when the source is faster than the target (a 1 kHz F/T
                                      sensor at 30 Hz), the mean of the source samples in the target
                                      period that ends at the frame, (t_j - 1/fps, t_j]; otherwise (the
                                      same rate, or slower: 20 Hz Open-X at 30 Hz) linear interpolation
    images and actions (and rewards)  the nearest previous source frame (a command or a camera frame
                                      holds until the next one)

Why average: point-sampling a force at 30 Hz aliases every component above the 15 Hz Nyquist limit onto
a low frequency at full amplitude, exactly the contact transients the paper forecasts; the mean over
the period (a box filter, what the simulator reports for each control period) attenuates a component
of frequency f by |sinc(f / fps)| (a 29 Hz vibration to 3 %) and keeps a step a step (one intermediate
frame where the step falls inside a period). The period is the one *ending* at the frame, so a frame
never averages in samples from after its own time (the history stays causal).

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
    # `average`: source samples [period_start, period_end) fall in target frame j's period; None when the
    # source is not faster than the target (then `average` interpolates linearly).
    period_start: Int[np.ndarray, " t"] | None = None
    period_end: Int[np.ndarray, " t"] | None = None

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
        start = end = None
        if np.median(np.diff(ts)) < 1.0 / fps - TOLERANCE_S:  # the source is faster: box-average each period
            end = previous + 1  # samples at or before t_j (within the tolerance)
            start = np.searchsorted(ts, times - 1.0 / fps + TOLERANCE_S, side="right")  # after t_j - 1/fps
            start = np.minimum(start, end - 1)  # at least the frame's own previous sample
        return cls(previous, lower, np.clip(frac, 0.0, 1.0), times, start, end)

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


    def average(self, x: Float[np.ndarray, "s ..."]) -> Float[np.ndarray, "t ..."]:
        """F/T and effort: the mean over each target period when downsampling, else `linear` (see above)."""
        if self.period_start is None:
            return self.linear(x)
        x = np.asarray(x)
        csum = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0, dtype=np.float64)])
        count = (self.period_end - self.period_start).reshape(-1, *([1] * (x.ndim - 1)))
        return ((csum[self.period_end] - csum[self.period_start]) / count).astype(x.dtype)


class NonMonotonic(ValueError):
    """Source timestamps that do not increase; `step` is the first offending source frame."""

    def __init__(self, step: int):
        self.step = step
        super().__init__(f"timestamps must increase strictly; step {step} is not after step {step - 1}")
