"""Resampling to the training rate: identity at the source rate, linear for continuous streams, nearest
previous frame for images and actions, float32 timestamps tolerated, non-increasing timestamps named."""

from __future__ import annotations

import numpy as np
import pytest

from psr_jax.data.resample import NonMonotonic, Resampler


def test_identity_at_the_source_rate_even_with_float32_timestamps():
    ts = (np.arange(45) / 30).astype(np.float32)  # LeRobot stores timestamps as float32
    x = np.random.default_rng(0).normal(size=(45, 6)).astype(np.float32)
    rs = Resampler.build(ts, 30)
    assert rs.num_frames == 45
    np.testing.assert_array_equal(rs.linear(x), x)
    np.testing.assert_array_equal(rs.hold(x), x)


def test_downsample_50_to_30_and_upsample_20_to_30():
    ts = np.arange(51) / 50  # 1 s at 50 Hz
    x = (3.0 * ts + 1.0)[:, None]
    rs = Resampler.build(ts, 30)
    t = np.arange(31) / 30
    assert rs.num_frames == 31
    np.testing.assert_allclose(rs.linear(x)[:, 0], 3.0 * t + 1.0, rtol=1e-12)  # linear is exact on a line
    np.testing.assert_array_equal(rs.previous, np.floor(t * 50 + 1e-9).astype(int))
    up = Resampler.build(np.arange(21) / 20, 30)
    np.testing.assert_array_equal(up.previous[:7], [0, 0, 1, 2, 2, 3, 4])  # frame j at j/30 s holds floor(2j/3)
    np.testing.assert_allclose(up.frac[:4], [0, 2 / 3, 1 / 3, 0], atol=1e-12)


def test_non_increasing_timestamps_name_the_step():
    with pytest.raises(NonMonotonic, match="step 3 is not after step 2") as e:
        Resampler.build(np.array([0.0, 0.1, 0.2, 0.2, 0.3]), 30)
    assert e.value.step == 3
