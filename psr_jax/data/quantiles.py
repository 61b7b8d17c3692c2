"""Norm stats in one streaming pass: a mergeable per-channel quantile sketch (q01/q99) plus exact moments.

openpi computes q01/q99 with 5,000-bin histograms over a second pass (openpi issue 504: hours on large
datasets); `rlds.write_dataset` by default keeps the whole training split in memory for exact quantiles.
`QuantileSketch` instead holds a bounded summary per channel, updated episode by episode, so an import
streams with memory bounded by one episode plus the sketch, and two sketches merge (`merge`) into the
sketch of the union (parallel or per-shard imports).

The sketch is a stack of compactors (Manku-Rajagopalan-Lindsay / KLL with equal capacities, deterministic):
level l holds up to `k` values of weight 2^l per channel; a full level is sorted and every other value
(offset alternating between compactions) moves up one level with twice the weight. Until the first
compaction (n <= k values) nothing is dropped and the quantiles are exactly `np.quantile`'s (linear
interpolation). Error bound: each compaction at level l moves any rank by at most 2^l and level l
compacts at most n / (k 2^l) times, so every rank is off by at most L n / k, with L = ceil(log2(n / k))
levels, i.e. a worst-case rank error of L / k (k = 4096, n = 10^7: 0.3% of the ranks). Alternating
offsets make the errors of successive compactions cancel: measured with k = 4096 on 10^6 and 5 x 10^6
heavy-tailed values per channel (12 channels, 500-frame episodes), the q01/q99 ranks are off by at most
3.4e-4 (mean 1.2e-4), the bound being 2.0e-3 / 2.7e-3 (tests/test_quantiles.py checks the bound and
prints the error at smaller k).

mean and std (population, as openpi's) are exact: Chan et al.'s pairwise update of (count, mean, M2) in
float64.

Shape letters: n values, c channels.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from jaxtyping import Float

from openpi_bridge.norm_stats import NormStats

DEFAULT_K = 4096
"""Values per level and channel: the worst-case rank error is ceil(log2(n / k)) / k."""


class QuantileSketch:
    """Per-channel quantiles of a stream of float[..., c] arrays (see the module docstring)."""

    def __init__(self, channels: int, k: int = DEFAULT_K, *, key: str = "<array>"):
        if k < 2 or k % 2:
            raise ValueError(f"QuantileSketch: k must be an even number >= 2, got {k}")
        self.channels, self.k, self.key = channels, k, key
        self.levels: list[np.ndarray] = [np.zeros((0, channels), np.float32)]
        self._offsets: list[int] = [0]
        self.count = 0
        self._mean = np.zeros(channels, np.float64)
        self._m2 = np.zeros(channels, np.float64)

    # ------------------------------------------------------------------ updating

    def add(self, x: Float[np.ndarray, "... c"]) -> QuantileSketch:
        arr = np.asarray(x, np.float32)
        arr = arr.reshape(-1, 1) if arr.ndim == 0 else arr
        flat = arr.reshape(int(np.prod(arr.shape[:-1])), arr.shape[-1])
        if flat.shape[1] != self.channels:
            raise ValueError(f"{self.key}: expected {self.channels} channels, got shape {list(np.shape(x))}")
        if not np.all(np.isfinite(flat)):
            bad = np.argwhere(~np.isfinite(flat))[0]
            raise ValueError(f"{self.key}: non-finite value {flat[tuple(bad)]} at sample {bad[0]}, channel {bad[1]}")
        if not flat.shape[0]:
            return self
        self._add_moments(flat.shape[0], flat.astype(np.float64).mean(0), flat.astype(np.float64).var(0) * flat.shape[0])
        self.levels[0] = np.concatenate([self.levels[0], flat])
        self._compact()
        return self

    def merge(self, other: QuantileSketch) -> QuantileSketch:
        """Adds `other`'s values (as summarized by it) to this sketch; `other` is unchanged."""
        if other.channels != self.channels or other.k != self.k:
            raise ValueError(f"{self.key}: cannot merge a sketch of {other.channels} channels (k={other.k}) into "
                             f"one of {self.channels} (k={self.k})")
        if other.count:
            self._add_moments(other.count, other._mean, other._m2)
            for lvl, values in enumerate(other.levels):
                self._level(lvl)
                self.levels[lvl] = np.concatenate([self.levels[lvl], values])
            self._compact()
        return self

    def _add_moments(self, n: int, mean: np.ndarray, m2: np.ndarray) -> None:
        total = self.count + n
        delta = mean - self._mean
        self._mean = self._mean + delta * (n / total)
        self._m2 = self._m2 + m2 + delta**2 * (self.count * n / total)
        self.count = total

    def _level(self, lvl: int) -> None:
        while len(self.levels) <= lvl:
            self.levels.append(np.zeros((0, self.channels), np.float32))
            self._offsets.append(0)

    def _compact(self) -> None:
        lvl = 0
        while lvl < len(self.levels):
            buf = self.levels[lvl]
            if buf.shape[0] > self.k:
                full = np.sort(buf, axis=0)  # per channel: each column is its own sketch
                m = full.shape[0] - full.shape[0] % 2
                off = self._offsets[lvl]
                self._offsets[lvl] ^= 1
                self._level(lvl + 1)
                self.levels[lvl + 1] = np.concatenate([self.levels[lvl + 1], full[off:m:2]])
                self.levels[lvl] = full[m:]  # an odd one out stays (weight unchanged)
            lvl += 1

    # ------------------------------------------------------------------ reading

    @property
    def num_retained(self) -> int:
        return sum(v.shape[0] for v in self.levels)

    @property
    def rank_error_bound(self) -> float:
        """Worst-case error of any quantile's rank, as a fraction of the count (0 while exact)."""
        compacted = len(self.levels) - 1
        return compacted / self.k if compacted else 0.0

    def quantiles(self, qs: Float[np.ndarray, " q"]) -> Float[np.ndarray, "q c"]:
        """Per-channel quantiles at `qs` in [0, 1]; exactly `np.quantile(x, qs, axis=0)` while n <= k."""
        if self.count < 1:
            raise ValueError(f"{self.key}: no values")
        values = np.concatenate(self.levels)
        weights = np.concatenate([np.full(v.shape[0], 2**lvl, np.int64) for lvl, v in enumerate(self.levels)])
        order = np.argsort(values, axis=0, kind="stable")
        total = int(weights.sum())
        pos = np.asarray(qs, np.float64) * (total - 1)  # positions in the expanded sorted sequence
        lo = np.floor(pos).astype(np.int64)
        frac = pos - lo
        hi = np.minimum(lo + 1, total - 1)
        out = np.empty((len(pos), self.channels), np.float64)
        for c in range(self.channels):
            sv = values[order[:, c], c].astype(np.float64)
            cum = np.cumsum(weights[order[:, c]])
            v_lo, v_hi = sv[np.searchsorted(cum, lo, side="right")], sv[np.searchsorted(cum, hi, side="right")]
            out[:, c] = v_lo + frac * (v_hi - v_lo)
        return out

    def norm_stats(self) -> NormStats:
        """openpi's NormStats: exact mean/std, sketched q01/q99."""
        if self.count < 2:
            raise ValueError(f"{self.key}: need at least 2 samples to compute stats, got {self.count}")
        q01, q99 = self.quantiles(np.array([0.01, 0.99]))
        return NormStats(mean=self._mean, std=np.sqrt(self._m2 / self.count), q01=q01, q99=q99)


class TaskSketches:
    """One `QuantileSketch` per (task, norm-stats key), created on first use."""

    def __init__(self, k: int = DEFAULT_K):
        self.k = k
        self.sketches: dict[str, dict[str, QuantileSketch]] = {}

    def add(self, task: str, key: str, x: np.ndarray) -> None:
        per_task = self.sketches.setdefault(task, {})
        if key not in per_task:
            per_task[key] = QuantileSketch(np.shape(x)[-1], self.k, key=f"{task}/{key}")
        per_task[key].add(x)

    def merge(self, other: TaskSketches) -> TaskSketches:
        for task, per_task in other.sketches.items():
            for key, sketch in per_task.items():
                mine = self.sketches.setdefault(task, {})
                if key not in mine:
                    mine[key] = QuantileSketch(sketch.channels, sketch.k, key=sketch.key)
                mine[key].merge(sketch)
        return self

    def norm_stats(self) -> dict[str, dict[str, NormStats]]:
        return {task: {key: s.norm_stats() for key, s in per_task.items()} for task, per_task in self.sketches.items()}

    def rank_error_bound(self) -> float:
        return max((s.rank_error_bound for p in self.sketches.values() for s in p.values()), default=0.0)


def rank_error(values: Float[np.ndarray, "n c"], estimates: Float[np.ndarray, " c"], q: float) -> Float[np.ndarray, " c"]:
    """|fraction of `values` below `estimates` - q| per channel: how far an estimated quantile's rank is off."""
    below = np.mean(np.asarray(values) < np.asarray(estimates)[None], axis=0)
    at_or_below = np.mean(np.asarray(values) <= np.asarray(estimates)[None], axis=0)
    # any rank in [below, at_or_below] is the estimate's (ties); distance from q to that interval
    return np.maximum(0.0, np.maximum(below - q, q - at_or_below))


def levels_needed(n: int, k: int) -> int:
    return max(0, math.ceil(math.log2(n / k))) if n > k else 0


def sketch_stats_of(arrays: Mapping[str, np.ndarray], k: int = DEFAULT_K) -> dict[str, NormStats]:
    """Convenience: NormStats per key of whole arrays through the sketch."""
    return {key: QuantileSketch(np.shape(x)[-1], k, key=key).add(x).norm_stats() for key, x in arrays.items()}
