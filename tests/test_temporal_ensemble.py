"""Temporal ensembling of overlapping chunks (`psr_train.temporal_ensemble`) against hand-computed examples.

Chunks of k = 3 steps with one joint; m = ln 2, so the weights of n predictions of one step, oldest first,
are 1, 1/2, 1/4, ... over their sum (1.5 for two, 1.75 for three).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from psr_train.temporal_ensemble import EnsembleConfig, EnsembledPolicy, TemporalEnsembler

HALVING = EnsembleConfig(decay=math.log(2))


def chunk(*values: float) -> np.ndarray:
    return np.array(values, np.float64)[:, None]  # float64[k, J = 1]


def test_weights_follow_acts_convention_oldest_first():
    np.testing.assert_allclose(HALVING.weights(3), [1 / 1.75, 0.5 / 1.75, 0.25 / 1.75], rtol=1e-15)
    np.testing.assert_array_equal(EnsembleConfig(decay=0.0).weights(4), [0.25] * 4)  # m = 0: the plain mean
    w = EnsembleConfig(decay=0.01).weights(2)  # ACT's default: the older prediction weighs slightly more
    assert w[0] > w[1] and w.sum() == pytest.approx(1.0)
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match="finite number >= 0"):
            EnsembleConfig(decay=bad)


def test_replan_every_step_by_hand():
    ens = TemporalEnsembler(HALVING)
    np.testing.assert_array_equal(ens.update(chunk(0, 10, 20)), chunk(0, 10, 20))  # step 0: one chunk
    # step 1: steps 1, 2 have the chunk of step 0 (weight 1) and this one (1/2); step 3 only this one.
    np.testing.assert_allclose(ens.update(chunk(100, 110, 120)),
                               chunk((10 + 50) / 1.5, (20 + 55) / 1.5, 120), rtol=1e-15)  # 40, 50, 120
    # step 2: three chunks cover step 2: 20 (oldest, 1), 110 (1/2), 200 (1/4).
    np.testing.assert_allclose(ens.update(chunk(200, 210, 220)),
                               chunk((20 + 55 + 50) / 1.75, (120 + 105) / 1.5, 220), rtol=1e-15)  # 500/7, 150, 220
    # step 3: the chunk of step 0 ended at step 2; 120 (1), 210 (1/2), 300 (1/4).
    got = ens.update(chunk(300, 310, 320))
    np.testing.assert_allclose(got[0], [(120 + 105 + 75) / 1.75], rtol=1e-15)  # 1200/7
    assert ens.step == 4 and len(ens.covering(4)) == 2 and len(ens.covering(5)) == 1  # chunks of steps 2, 3; 3


def test_replan_every_second_step_by_hand():
    ens = TemporalEnsembler(HALVING)
    first = ens.update(chunk(0, 10, 20))  # step 0
    ens.observe()  # step 1 runs first[1] = 10, no query
    assert first[1, 0] == 10
    # step 2: 20 (chunk of step 0, weight 1) and 200 (1/2); steps 3, 4 only the new chunk.
    np.testing.assert_allclose(ens.update(chunk(200, 210, 220)), chunk(120 / 1.5, 210, 220), rtol=1e-15)  # 80
    ens.observe()  # step 3 runs 210
    # step 4: 220 (1) and 400 (1/2) = 420 / 1.5 = 280; the chunk of step 0 covers nothing any more.
    np.testing.assert_allclose(ens.update(chunk(400, 410, 420)), chunk(280, 410, 420), rtol=1e-15)
    with pytest.raises(ValueError, match="no stored chunk covers step 7"):
        ens.action(7)


def test_interval_of_a_whole_chunk_changes_nothing_and_reset_starts_over():
    ens = TemporalEnsembler(HALVING)
    rng = np.random.default_rng(0)
    for _ in range(3):  # R = k = 3: chunks never overlap, so each comes back bit for bit
        c = rng.normal(size=(3, 14)).astype(np.float32)
        got = ens.update(c)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, c)
        ens.observe()
        ens.observe()
    ens.update(chunk(0, 10, 20))  # a fresh chunk at step 9, then a new episode
    ens.reset()
    assert ens.step == 0 and ens.covering(0) == []
    np.testing.assert_array_equal(ens.update(chunk(5, 6, 7)), chunk(5, 6, 7))
    with pytest.raises(ValueError, match="chunk of 2 joints after chunks of 1"):
        ens.update(np.zeros((3, 2)))


class Fixed:
    """Returns the listed chunks in turn; counts observe and reset calls."""

    def __init__(self, chunks):
        self.chunks, self.calls, self.observed, self.resets = chunks, 0, 0, 0
        self.name = "fixed"

    def reset(self, episode=None):
        self.resets += 1

    def infer(self, observation):
        self.calls += 1
        return {"actions": self.chunks[self.calls - 1], "extra": self.calls}

    def observe(self, observation):
        self.observed += 1


def test_policy_wrapper_counts_steps_and_passes_calls_through():
    inner = Fixed([chunk(0, 10, 20), chunk(200, 210, 220), chunk(1, 2, 3)])
    policy = EnsembledPolicy(inner, HALVING)
    assert policy.name == "fixed+ensemble0.693147"
    policy.reset()
    np.testing.assert_array_equal(policy.infer({})["actions"], chunk(0, 10, 20))
    policy.observe({})
    out = policy.infer({})
    np.testing.assert_allclose(out["actions"], chunk(80, 210, 220), rtol=1e-15)  # as R = 2 above
    assert out["extra"] == 2 and inner.observed == 1
    policy.reset()  # a new episode: the wrapped policy's reset, and no stored chunk
    assert inner.resets == 2
    np.testing.assert_array_equal(policy.infer({})["actions"], chunk(1, 2, 3))
