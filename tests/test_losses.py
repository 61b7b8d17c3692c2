"""Eq. (1) loss and the persistence baseline against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from psr_jax import losses
from psr_jax.config import LossWeights, get_config
from psr_jax.decoder import Predictions


def _constructed():
    """B=2, h=3, C_ft=2, C_eff=1, p=2, A=3."""
    ft_history = np.array(
        [[[0.0, 0.0], [5.0, 5.0], [1.0, 2.0]],  # example 0: all frames valid, last = (1, 2)
         [[9.0, 9.0], [0.5, -1.0], [2.0, 0.0]]],  # example 1: frame 0 before the episode start
        np.float32,
    )  # fmt: skip
    effort_history = np.array([[[1.0], [2.0], [3.0]], [[7.0], [4.0], [-1.0]]], np.float32)
    history_mask = np.array([[True, True, True], [False, True, True]])
    targets = {
        "future_ft": np.array([[[2.0, 2.0], [3.0, 4.0]], [[2.0, 1.0], [100.0, 100.0]]], np.float32),
        "future_effort": np.array([[[3.0], [5.0]], [[0.0], [100.0]]], np.float32),
        "future_mask": np.array([[True, True], [True, False]]),  # example 1's episode ends after 1 step
        "displacement": np.array([[1.0, -2.0, 100.0], [100.0, 100.0, 100.0]], np.float32),
        "displacement_mask": np.array([[True, True, False], [False, False, False]]),
    }
    return ft_history, effort_history, history_mask, targets


def test_persistence_baseline_equals_hand_computed_errors():
    ft_history, effort_history, history_mask, targets = _constructed()
    # "Zero displacement" in the normalized target space: normalize(0) per joint, here -0.5 and 0.5.
    zero = np.array([[-0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]], np.float32)
    pred = losses.persistence_baseline(ft_history, effort_history, history_mask, 2, zero)
    np.testing.assert_array_equal(np.asarray(pred.future_ft[0]), [[1.0, 2.0], [1.0, 2.0]])
    np.testing.assert_array_equal(np.asarray(pred.future_ft[1]), [[2.0, 0.0], [2.0, 0.0]])
    np.testing.assert_array_equal(np.asarray(pred.displacement), zero)
    mse = losses.prediction_mse(pred, targets)
    # F/T squared errors: ex0 (1,0),(2,2) -> 1+0+4+4 = 9; ex1 step 0 (0,1) -> 1; 6 valid elements
    np.testing.assert_allclose(float(mse["ft"]), 10.0 / 6.0, rtol=1e-6)
    # effort: ex0 last 3 -> (0, 2) -> 0+4; ex1 last -1 -> (1) -> 1; 3 valid elements
    np.testing.assert_allclose(float(mse["effort"]), 5.0 / 3.0, rtol=1e-6)
    # displacement: (-0.5, 0.5) vs (1, -2) -> (1.5^2 + 2.5^2) / 2
    np.testing.assert_allclose(float(mse["displacement"]), (2.25 + 6.25) / 2, rtol=1e-6)
    sse = losses.prediction_sse(pred, targets)
    assert [float(x) for x in sse["ft"]] == [10.0, 6.0]


def test_last_observed_uses_last_valid_frame_and_zero_without_one():
    values = np.arange(12, dtype=np.float32).reshape(2, 3, 2)
    mask = np.array([[True, True, False], [False, False, False]])
    np.testing.assert_array_equal(np.asarray(losses.last_observed(values, mask)), [[2.0, 3.0], [0.0, 0.0]])


def test_stage1_loss_weights_terms_as_eq1():
    _, _, _, targets = _constructed()
    pred = Predictions(
        future_ft=np.zeros((2, 2, 2), np.float32),
        future_effort=np.zeros((2, 2, 1), np.float32),
        displacement=np.zeros((2, 3), np.float32),
    )
    # mse ft = (4+4+9+16 + 4+1)/6 = 38/6; effort = (9+25+0)/3 = 34/3; disp = (1+4)/2 = 2.5
    loss, metrics = losses.stage1_loss(pred, targets, np.float32(3.0), get_config("tiny"))
    np.testing.assert_allclose(float(loss), 38 / 6 + 34 / 3 + 0.1 * 2.5 + 0.001 * 3.0, rtol=1e-6)
    np.testing.assert_allclose(float(metrics["mse/effort"]), 34 / 3, rtol=1e-6)
    loss2, _ = losses.stage1_loss(pred, targets, 3.0, LossWeights(alpha=0.0, beta=0.0, gamma=1.0, delta=1.0))
    np.testing.assert_allclose(float(loss2), 2.5 + 3.0, rtol=1e-6)


def test_masked_targets_may_be_nan():
    ft_history, effort_history, history_mask, targets = _constructed()
    targets = {k: np.array(v) for k, v in targets.items()}
    targets["future_ft"][1, 1] = np.nan
    targets["displacement"][1] = np.nan
    pred = losses.persistence_baseline(ft_history, effort_history, history_mask, 2, np.zeros((2, 3), np.float32))
    np.testing.assert_allclose(float(losses.prediction_mse(pred, targets)["ft"]), 10.0 / 6.0, rtol=1e-6)


def test_no_valid_element_gives_zero():
    assert float(losses.masked_mse(np.ones((2, 3), np.float32), np.zeros((2, 3), np.float32), np.zeros((2,), bool))) == 0.0


def test_missing_or_misshapen_targets_are_named():
    ft_history, effort_history, history_mask, targets = _constructed()
    pred = losses.persistence_baseline(ft_history, effort_history, history_mask, 2, np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError, match="missing key 'future_mask'"):
        losses.prediction_mse(pred, {k: v for k, v in targets.items() if k != "future_mask"})
    bad = dict(targets, displacement_mask=np.ones((2, 4), bool))
    with pytest.raises(ValueError, match=r"displacement_mask: expected bool\[B=2, A=3\], got bool\[2, 4\]"):
        losses.prediction_mse(pred, bad)
