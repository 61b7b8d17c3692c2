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


def _amplitude(x: np.ndarray, t: np.ndarray, f: float) -> float:
    """Amplitude of the f Hz component of x(t) (least squares on sin / cos)."""
    basis = np.stack([np.sin(2 * np.pi * f * t), np.cos(2 * np.pi * f * t), np.ones_like(t)], 1)
    (a, b, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return float(np.hypot(a, b))


@pytest.mark.parametrize("freq", [29.0, 31.0, 61.0])
def test_force_above_nyquist_from_1khz_is_attenuated_not_aliased(freq):
    ts = np.arange(4001) / 1000  # 4 s of F/T at 1 kHz
    x = np.sin(2 * np.pi * freq * ts)[:, None]
    rs = Resampler.build(ts, 30)
    t = rs.times
    alias = abs(freq - 30 * round(freq / 30))  # 29, 31, 61 Hz alias to 1 Hz at 30 Hz
    # Point sampling (what `linear` does at 1 kHz -> 30 Hz) keeps the full amplitude at the alias frequency.
    assert _amplitude(rs.linear(x)[:, 0], t, alias) > 0.95
    # The period mean attenuates it to |sinc(f / 30)| (box filter of 1/30 s on 33-34 samples): < 4 %.
    out = rs.average(x)[:, 0]
    want = abs(np.sinc(freq / 30))
    assert _amplitude(out, t, alias) < 0.04
    assert abs(_amplitude(out, t, alias) - want) < 0.01
    assert np.abs(out).max() < 0.06


def test_force_step_stays_a_step_and_the_period_mean_is_causal():
    ts = np.arange(1001) / 1000
    x = np.where(ts >= 0.5 - 1e-9, 5.0, -1.0)[:, None]  # a contact: -1 N to 5 N at t = 0.5 s (frame 15)
    rs = Resampler.build(ts, 30)
    out = rs.average(x)[:, 0]
    # Frames up to 14 see only -1; frame 15 averages (0.4667, 0.5]: samples 467..500 ms, the last one 5 N.
    np.testing.assert_array_equal(out[:15], -1.0)
    np.testing.assert_allclose(out[15], (33 * -1.0 + 5.0) / 34, rtol=1e-12)
    np.testing.assert_array_equal(out[16:], 5.0)
    # Every frame is the mean of its own period's samples, each at or before the frame's time.
    for j in (1, 15, 29):
        lo, hi = rs.period_start[j], rs.period_end[j]
        assert ts[hi - 1] <= rs.times[j] + 1e-9 and ts[lo] > rs.times[j] - 1 / 30
        np.testing.assert_allclose(out[j], x[lo:hi, 0].mean(), rtol=1e-12)


def test_average_is_linear_when_not_downsampling():
    up = Resampler.build(np.arange(21) / 20, 30)  # 20 Hz Open-X at 30 Hz: interpolated
    x = np.arange(21, dtype=np.float64)[:, None] ** 2
    np.testing.assert_array_equal(up.average(x), up.linear(x))
    same = Resampler.build(np.arange(45) / 30, 30)
    np.testing.assert_array_equal(same.average(x[:21].repeat(3, 0)[:45]), x[:21].repeat(3, 0)[:45])


def test_importer_averages_1khz_ft_and_interpolates_joints():
    from psr_jax.data.importer import convert_episode
    from psr_jax.data.mapping import ImportMapping
    from psr_jax.data.source import SourceEpisode

    ts = np.arange(2001) / 1000  # 2 s at 1 kHz
    values = {
        "force": np.sin(2 * np.pi * 29.0 * ts)[:, None].repeat(6, 1).astype(np.float32),
        "effort": np.sin(2 * np.pi * 31.0 * ts)[:, None].astype(np.float32),
        "state": (3.0 * ts + 1.0)[:, None].astype(np.float32),
        "action": np.sin(2 * np.pi * 29.0 * ts)[:, None].astype(np.float32),
        "image": np.zeros((ts.size, 4, 4, 3), np.uint8),
    }
    src = SourceEpisode(index=0, name="episode 0", num_steps=ts.size, keys=set(values), fetch=values.__getitem__, timestamps=ts)
    mapping = ImportMapping.from_dict({"task": "t", "language": {"text": "go"}, "cameras": {"base_0_rgb": "image"},
                                       "ft": ["force"], "joint_state": ["state"], "joint_effort": ["effort"],
                                       "action": ["action"]})
    ep = convert_episode(src, mapping, source_fps=1000)
    t = np.arange(61) / 30
    assert ep.num_steps == 61
    assert np.abs(ep.ft).max() < 0.06 and np.abs(ep.joint_effort).max() < 0.06  # attenuated, not aliased to 1 Hz
    np.testing.assert_allclose(ep.joint_state[:, 0], 3.0 * t + 1.0, rtol=1e-5)  # interpolated
    # Actions are held (the command in force at the frame): the last raw sample at or before j / 30 s.
    np.testing.assert_array_equal(ep.action[:, 0], values["action"][np.floor(t * 1000 + 1e-6).astype(int), 0])
