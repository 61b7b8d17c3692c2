"""A linear reference forecaster for Stage 1: ridge regression from the history window to Eq. (1)'s targets.

`psr eval stage1` sets it beside persistence so that every Stage-1 table says how much of the future a
linear model already predicts. It sees exactly what the prediction decoder is scored on, in the same
normalized space and with the same masks (`psr_jax.data.windowing`, `psr_jax.losses.prediction_sse`):

    x = [ft_history, joint_state_history, joint_effort_history]   masked channels and masked frames -> 0
        ++ history_mask (one indicator per frame) ++ 1            f = h (C_ft + A + C_eff) + h + 1 features
    y = [future_ft, future_effort, displacement] - persistence    y = p C_ft + p C_eff + A columns

i.e. the change from persistence (the last observed frame repeated, zero displacement:
`psr_jax.losses.persistence_baseline`); the forecast is persistence + x W. Fitting the change means the
ridge penalty shrinks towards persistence: lambda -> infinity is persistence exactly, so the ridge is never
worse than persistence on the data it is fitted on.

Fit (one map per task: a task's channel masks are fixed, so one set of normal equations serves every
column; the Stage-1 model knows the task from its prompt):

    (X^T X + lambda D) W = X^T Y         D = I with a 0 for the intercept (the intercept is not shrunk)

X^T X [f, f] and X^T Y [f, y] are summed over batches in float64 (`NormalEquations`), so memory is
O(f (f + y)) whatever the number of windows (paper sizes: f = 781, y = 992). Only windows with a complete
future (t + p <= T - 1: every target step inside the episode) enter a fit; target entries outside the
channel masks (padded or idle-arm channels) are zeroed and never scored. lambda is chosen per target from
`RidgeConfig.lambdas` on a validation slice of the TRAINING split (its last `validation_fraction` of each
task's training episodes, whole episodes), by the validation SSE computed from that slice's own normal
equations; the map is then refitted on every training window. Held-out windows never choose anything.

Shape letters: b batch, h history, p prediction horizon, c channels, a action dims, f features, y target
columns. No einsums.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from typing import Any

import beartype
import jaxtyping
import numpy as np
from jaxtyping import Bool, Float

from psr_jax.losses import TARGETS, persistence_baseline

typecheck = jaxtyping.jaxtyped(typechecker=beartype.beartype)


@dataclasses.dataclass(frozen=True)
class RidgeConfig:
    # The regularisation strengths tried on the validation slice (the features are normalized to about
    # [-1, 1] by the task's q01/q99, so one grid serves every task).
    lambdas: tuple[float, ...] = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)
    validation_fraction: float = 0.2  # of each task's training episodes (at least 1 once there are 2)
    # A task with a single training episode has no validation slice: this fixed strength is used.
    default_lambda: float = 1.0

    def __post_init__(self) -> None:
        if not self.lambdas or any(not (math.isfinite(x) and x > 0) for x in (*self.lambdas, self.default_lambda)):
            raise ValueError(f"RidgeConfig: lambdas must be finite and > 0, got {self.lambdas}, {self.default_lambda}")
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(f"RidgeConfig.validation_fraction must be in (0, 1), got {self.validation_fraction}")

    def validation_episodes(self, n: int) -> int:
        """How many of a task's n training episodes form its validation slice."""
        return 0 if n < 2 else min(n - 1, max(1, round(self.validation_fraction * n)))


def _np(x: Any, dtype: Any = np.float64) -> np.ndarray:
    return np.asarray(x, dtype)


def _per_example(mask: Any, b: int) -> np.ndarray:
    m = np.asarray(mask, bool)
    return np.broadcast_to(m, (b, m.shape[-1])) if m.ndim == 1 else m


def _channel_mask(batch: Mapping[str, Any], key: str, like: str) -> np.ndarray:
    """bool[b, c] of an optional channel mask (absent: every channel real)."""
    b, _, c = np.shape(batch[like])
    return np.ones((b, c), bool) if batch.get(key) is None else _per_example(batch[key], b)


@typecheck
def features(batch: Mapping[str, Any]) -> Float[np.ndarray, "b f"]:
    """The ridge's inputs of a batch of windows (module docstring): the three normalized histories with
    masked channels (ft_mask, joint_mask, effort_mask) and frames outside the episode (history_mask) set to
    0, one indicator per frame, and the intercept."""
    frames = np.asarray(batch["history_mask"], bool)  # [b, h]
    b = frames.shape[0]
    streams = (("ft_history", _channel_mask(batch, "ft_mask", "ft_history")),
               ("joint_state_history", _per_example(batch["joint_mask"], b)),
               ("joint_effort_history", _channel_mask(batch, "effort_mask", "joint_effort_history")))
    parts = [np.where(frames[:, :, None] & mask[:, None, :], _np(batch[key]), 0.0).reshape(b, -1)
             for key, mask in streams]
    return np.concatenate([*parts, frames.astype(np.float64), np.ones((b, 1))], axis=1)


def persistence(batch: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(future_ft [b, p, c_ft], future_effort [b, p, c_eff], displacement [b, a]) of the persistence baseline."""
    p = np.shape(batch["future_ft"])[1]
    base = persistence_baseline(batch["ft_history"], batch["joint_effort_history"], batch["history_mask"], p,
                                batch["displacement_zero"])
    return _np(base.future_ft), _np(base.future_effort), _np(base.displacement)


def target_columns(p: int, c_ft: int, c_eff: int, a: int) -> dict[str, slice]:
    """Which columns of y hold which target."""
    n_ft, n_eff = p * c_ft, p * c_eff
    return {"ft": slice(0, n_ft), "effort": slice(n_ft, n_ft + n_eff),
            "displacement": slice(n_ft + n_eff, n_ft + n_eff + a)}


@typecheck
def residual_targets(batch: Mapping[str, Any]) -> tuple[Float[np.ndarray, "b y"], Bool[np.ndarray, "b y"]]:
    """(targets - persistence, where each entry is scored): Eq. (1)'s masks (future_mask x ft_mask /
    effort_mask, displacement_mask), flattened in `target_columns` order; unscored entries hold 0."""
    ft, eff, disp = persistence(batch)
    b, p, _ = ft.shape
    steps = np.asarray(batch["future_mask"], bool)[:, :, None]
    masks = (steps & _channel_mask(batch, "ft_mask", "future_ft")[:, None, :],
             steps & _channel_mask(batch, "effort_mask", "future_effort")[:, None, :],
             _per_example(batch["displacement_mask"], b))
    changes = (_np(batch["future_ft"]) - ft, _np(batch["future_effort"]) - eff, _np(batch["displacement"]) - disp)
    y = np.concatenate([c.reshape(b, -1) for c in changes], axis=1)
    valid = np.concatenate([m.reshape(b, -1) for m in masks], axis=1)
    return np.where(valid, y, 0.0), valid


def complete(batch: Mapping[str, Any]) -> Bool[np.ndarray, " b"]:
    """Windows whose whole future lies inside the episode (t + p <= T - 1): the only ones a fit uses."""
    return np.asarray(batch["future_mask"], bool).all(axis=1)


@dataclasses.dataclass
class NormalEquations:
    """X^T X, X^T Y and the per-column sum of y^2 over the complete windows added so far (float64), and the
    column mask those windows share (a fit's masks are fixed: windows of one task)."""

    xtx: np.ndarray | None = None
    xty: np.ndarray | None = None
    yy: np.ndarray | None = None
    valid: np.ndarray | None = None  # bool[y]: the columns scored
    windows: int = 0

    def add(self, batch: Mapping[str, Any]) -> NormalEquations:
        rows = complete(batch)
        if not rows.any():
            return self
        x, (y, valid) = features(batch)[rows], (a[rows] for a in residual_targets(batch))
        if self.xtx is None:
            self.xtx, self.xty, self.yy = np.zeros((x.shape[1],) * 2), np.zeros((x.shape[1], y.shape[1])), np.zeros(y.shape[1])
            self.valid = valid[0].copy()
        if x.shape[1] != self.xtx.shape[0] or y.shape[1] != self.xty.shape[1]:
            raise ValueError(f"ridge: window sizes changed within one fit ({x.shape[1]} features, {y.shape[1]} "
                             f"target columns; the fit has {self.xtx.shape[0]}, {self.xty.shape[1]})")
        if (valid != self.valid[None]).any():
            raise ValueError("ridge: the target channel masks differ between the windows of one fit "
                             "(fit each task, i.e. each channel configuration, on its own)")
        self.xtx += x.T @ x
        self.xty += x.T @ y
        self.yy += np.sum(y * y, axis=0)
        self.windows += int(rows.sum())
        return self

    def __add__(self, other: NormalEquations) -> NormalEquations:
        if self.xtx is None:
            return other
        if other.xtx is None:
            return self
        if (self.valid != other.valid).any():
            raise ValueError("ridge: the target channel masks differ between the two fits' windows")
        return NormalEquations(self.xtx + other.xtx, self.xty + other.xty, self.yy + other.yy, self.valid,
                               self.windows + other.windows)


@typecheck
def solve(xtx: Float[np.ndarray, "f f"], xty: Float[np.ndarray, "f y"], lam: float) -> Float[np.ndarray, "f y"]:
    """W of (X^T X + lam D) W = X^T Y, D = I with 0 for the last feature (the intercept, not shrunk).
    lam > 0 and an intercept seen on every window keep the system positive definite."""
    if not lam > 0:
        raise ValueError(f"ridge: lambda must be > 0, got {lam}")
    d = np.full(xtx.shape[0], lam)
    d[-1] = 0.0
    return np.linalg.solve(xtx + np.diag(d), xty)


@typecheck
def column_sse(w: Float[np.ndarray, "f y"], eq: NormalEquations) -> Float[np.ndarray, " y"]:
    """Per column, sum over eq's windows of (y - x W)^2, from eq's sums alone:
    sum y^2 - 2 w . X^T y + w . X^T X w."""
    return eq.yy - 2.0 * np.sum(w * eq.xty, axis=0) + np.sum(w * (eq.xtx @ w), axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class RidgeMap:
    """One task's fitted map: persistence + x W (module docstring)."""

    weights: np.ndarray  # [f, y] float64
    columns: Mapping[str, slice]  # `target_columns`
    lambdas: Mapping[str, float]  # per target
    chosen_by: str  # "validation" | "default"
    fit_windows: int  # complete training windows of the final fit (validation slice included)
    validation_windows: int
    validation_episodes: int

    def predict(self, batch: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(future_ft [b, p, c_ft], future_effort [b, p, c_eff], displacement [b, a]) as float32."""
        ft, eff, disp = persistence(batch)
        change = features(batch) @ self.weights
        out = [base + change[:, self.columns[t]].reshape(base.shape) for t, base in zip(TARGETS, (ft, eff, disp),
                                                                                          strict=True)]
        return tuple(o.astype(np.float32) for o in out)

    def to_json(self) -> dict[str, Any]:
        return {"lambda": dict(self.lambdas), "chosen_by": self.chosen_by, "features": int(self.weights.shape[0]),
                "fit_windows": self.fit_windows, "validation_windows": self.validation_windows,
                "validation_episodes": self.validation_episodes}


def _shapes(batch: Mapping[str, Any]) -> dict[str, slice]:
    _, p, c_ft = np.shape(batch["future_ft"])
    return target_columns(p, c_ft, np.shape(batch["future_effort"])[2], np.shape(batch["displacement"])[1])


def fit(episodes: Iterable[Iterable[Mapping[str, Any]]], config: RidgeConfig = RidgeConfig()) -> RidgeMap:
    """One task's map from its training episodes, each an iterable of batches of that episode's windows (in
    the split's order; the last `config.validation_episodes(n)` form the validation slice)."""
    per_episode, columns = [], None
    for batches in episodes:
        eq = NormalEquations()
        for batch in batches:
            columns = columns or _shapes(batch)
            eq.add(batch)
        per_episode.append(eq)
    n_val = config.validation_episodes(len(per_episode))
    fit_eq, val_eq = NormalEquations(), NormalEquations()
    for i, eq in enumerate(per_episode):
        if i < len(per_episode) - n_val:
            fit_eq = fit_eq + eq
        else:
            val_eq = val_eq + eq
    everything = fit_eq + val_eq
    if everything.xtx is None:
        raise ValueError("ridge: no training window with a complete future (episodes shorter than p + 1 steps?)")
    if fit_eq.xtx is not None and val_eq.xtx is not None:
        chosen_by, lambdas = "validation", select_lambdas(fit_eq, val_eq, columns, config.lambdas)
    else:
        chosen_by, lambdas = "default", {t: config.default_lambda for t in TARGETS}
    w = np.zeros_like(everything.xty)
    for lam in sorted(set(lambdas.values())):
        solved = solve(everything.xtx, everything.xty, lam)
        for t in TARGETS:
            if lambdas[t] == lam:
                w[:, columns[t]] = solved[:, columns[t]]
    return RidgeMap(w, columns, lambdas, chosen_by, everything.windows, val_eq.windows, n_val)


def select_lambdas(fit_eq: NormalEquations, val_eq: NormalEquations, columns: Mapping[str, slice],
                   grid: Iterable[float]) -> dict[str, float]:
    """Per target, the lambda of `grid` whose fit on fit_eq has the least validation SSE on val_eq over the
    target's scored columns (ties: the larger lambda, the one nearer persistence)."""
    best: dict[str, tuple[float, float]] = {}
    for lam in sorted(grid):
        sse = column_sse(solve(fit_eq.xtx, fit_eq.xty, lam), val_eq)
        for t in TARGETS:
            s = float(np.sum(np.where(val_eq.valid[columns[t]], sse[columns[t]], 0.0)))
            if t not in best or s <= best[t][1]:
                best[t] = (lam, s)
    return {t: best[t][0] for t in TARGETS}
