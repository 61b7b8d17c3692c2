"""The streaming quantile sketch behind the import's one-pass norm stats: exact while small, within its
stated rank-error bound when compacting, mergeable, and exact in mean/std."""

from __future__ import annotations

import numpy as np
import pytest

from openpi_bridge.norm_stats import compute_norm_stats
from psr_jax.data.quantiles import QuantileSketch, TaskSketches, rank_error


def _episodes(rng, n_episodes, length, channels):
    """Heavy-tailed, drifting, episode-correlated values (as F/T spikes in contact-rich episodes)."""
    for e in range(n_episodes):
        t = np.arange(length)[:, None]
        base = np.sin(0.05 * t + e + np.arange(channels)) * (1 + e % 3)
        yield (base + rng.standard_t(2, size=(length, channels)) * 0.3 + 10 * (rng.random((length, channels)) < 0.01)).astype(np.float32)


def test_exact_while_nothing_is_compacted():
    rng = np.random.default_rng(0)
    sketch = QuantileSketch(5, k=4096)
    eps = list(_episodes(rng, 10, 300, 5))
    for ep in eps:
        sketch.add(ep)
    assert sketch.rank_error_bound == 0.0
    x = np.concatenate(eps)
    exact = compute_norm_stats(x)
    got = sketch.norm_stats()
    np.testing.assert_array_equal(got.q01, exact.q01)
    np.testing.assert_array_equal(got.q99, exact.q99)
    np.testing.assert_allclose(got.mean, exact.mean, rtol=1e-12)
    np.testing.assert_allclose(got.std, exact.std, rtol=1e-10)


@pytest.mark.parametrize("k", [256, 1024])
def test_rank_error_within_the_bound_and_reported(k, capsys):
    rng = np.random.default_rng(1)
    sketch = QuantileSketch(4, k=k)
    eps = list(_episodes(rng, 200, 500, 4))  # 10^5 values per channel
    for ep in eps:
        sketch.add(ep)
    x = np.concatenate(eps)
    assert sketch.num_retained <= (len(sketch.levels)) * (k + 1)  # bounded memory
    exact = compute_norm_stats(x)
    got = sketch.norm_stats()
    np.testing.assert_allclose(got.mean, exact.mean, rtol=1e-9)
    np.testing.assert_allclose(got.std, exact.std, rtol=1e-9)
    for q, est, ex in ((0.01, got.q01, exact.q01), (0.99, got.q99, exact.q99)):
        err = rank_error(x, est, q)
        assert np.all(err <= sketch.rank_error_bound), (q, err, sketch.rank_error_bound)
        rel = np.abs(est - ex) / (exact.q99 - exact.q01)
        with capsys.disabled():
            print(f"\nk={k} n={len(x)} q={q}: rank error max {err.max():.2e} (bound {sketch.rank_error_bound:.2e}), "
                  f"value error max {rel.max():.2e} of (q99 - q01)")


def test_merge_of_shards_is_within_the_bound_of_the_union():
    rng = np.random.default_rng(2)
    eps = list(_episodes(rng, 60, 400, 3))
    a, b = TaskSketches(k=512), TaskSketches(k=512)
    for i, ep in enumerate(eps):
        (a if i % 2 else b).add("t", "ft", ep)
    merged = a.merge(b).sketches["t"]["ft"]
    x = np.concatenate(eps)
    assert merged.count == x.shape[0]
    q01, q99 = merged.quantiles(np.array([0.01, 0.99]))
    assert np.all(rank_error(x, q01, 0.01) <= merged.rank_error_bound)
    assert np.all(rank_error(x, q99, 0.99) <= merged.rank_error_bound)
    np.testing.assert_allclose(merged.norm_stats().mean, x.astype(np.float64).mean(0), rtol=1e-9)


def test_zero_channels_and_errors():
    s = QuantileSketch(0).add(np.zeros((5, 0), np.float32))
    assert s.norm_stats().q01.shape == (0,)
    with pytest.raises(ValueError, match=r"t/ft: non-finite value nan at sample 1, channel 2"):
        QuantileSketch(3, key="t/ft").add(np.array([[0, 0, 0], [0, 0, np.nan]], np.float32))
    with pytest.raises(ValueError, match=r"expected 3 channels"):
        QuantileSketch(3).add(np.zeros((2, 4)))
