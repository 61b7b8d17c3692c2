"""`psr_eval.ridge`: the Stage-1 ridge reference against hand-solved numbers, the closed form, its masks.

(`psr eval stage1` writing ridge_mse / ridge_relative_reduction on a real run: test_eval_methods.py.)
"""

from __future__ import annotations

import numpy as np
import pytest
from psr_eval import offline, ridge


def _batch(ft_history, future_ft, *, ft_mask=None, future_mask=None, joint=0.0, effort=0.0):
    """Windows with h frames of C_ft F/T channels, one joint (masked out), one effort channel (masked out),
    p = future_ft.shape[1]: only the F/T target counts."""
    ft_history, future_ft = np.asarray(ft_history, np.float32), np.asarray(future_ft, np.float32)
    b, h, c = ft_history.shape
    p = future_ft.shape[1]
    return {
        "ft_history": ft_history,
        "joint_state_history": np.full((b, h, 1), joint, np.float32),
        "joint_effort_history": np.full((b, h, 1), effort, np.float32),
        "history_mask": np.ones((b, h), bool),
        "joint_mask": np.zeros((b, 1), bool),
        "ft_mask": np.ones((b, c), bool) if ft_mask is None else np.broadcast_to(np.asarray(ft_mask, bool), (b, c)),
        "effort_mask": np.zeros((b, 1), bool),
        "future_ft": future_ft,
        "future_effort": np.full((b, p, 1), effort, np.float32),
        "future_mask": np.ones((b, p), bool) if future_mask is None else np.asarray(future_mask, bool),
        "displacement": np.zeros((b, 1), np.float32),
        "displacement_mask": np.zeros((b, 1), bool),
        "displacement_zero": np.zeros((b, 1), np.float32),
    }


def test_solve_matches_the_hand_solved_two_feature_case():
    # x = (1, 2, 3) with an intercept, y = (1, 2, 2), lambda = 1 on the slope only:
    # X^T X + D = [[15, 6], [6, 3]], X^T y = [11, 5]  ->  slope (33 - 30) / 9 = 1/3, intercept (75 - 66) / 9 = 1
    # (least squares alone: slope 1/2, intercept 2/3; the intercept is mean(y) - slope mean(x) in both).
    x = np.array([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    y = np.array([[1.0], [2.0], [2.0]])
    w = ridge.solve(x.T @ x, x.T @ y, 1.0)
    np.testing.assert_allclose(w[:, 0], [1 / 3, 1.0], rtol=1e-12)
    with pytest.raises(ValueError, match="lambda must be > 0"):
        ridge.solve(x.T @ x, x.T @ y, 0.0)


def test_fit_of_one_episode_is_the_hand_solved_case_and_forecasts_persistence_plus_the_change():
    # h = 1, p = 1, one F/T channel: last F/T (1, 2, 3), next F/T (2, 4, 5), i.e. changes (1, 2, 2) = the case
    # above. One training episode: no validation slice, the default lambda 1. The frame indicator is the
    # intercept again (h = 1) but shrunk, so it gets no weight and the fit is the hand-solved one.
    episode = [_batch([[[1.0]], [[2.0]]], [[[2.0]], [[4.0]]]), _batch([[[3.0]]], [[[5.0]]])]
    fitted = ridge.fit([episode])
    assert fitted.chosen_by == "default" and fitted.lambdas == {"ft": 1.0, "effort": 1.0, "displacement": 1.0}
    assert fitted.fit_windows == 3 and fitted.validation_windows == 0
    ft, _, _ = fitted.predict(_batch([[[4.0]]], [[[0.0]]]))
    assert ft[0, 0, 0] == pytest.approx(4.0 + 4.0 / 3.0 + 1.0, abs=1e-6)  # persistence 4 + (1/3 * 4 + 1)


def test_streamed_fit_equals_the_augmented_least_squares_system():
    # The normal equations summed over batches == one lstsq of [X; sqrt(lambda) D] W = [Y; 0] on every window.
    rng = np.random.default_rng(0)
    hist, fut = rng.normal(size=(40, 3, 2)), rng.normal(size=(40, 2, 2))
    fut[:, :, 0] += 0.7 * hist[:, -1:, 0] - 0.3 * hist[:, :1, 1]
    episode = [_batch(hist[i:i + 8], fut[i:i + 8]) for i in range(0, 40, 8)]
    fitted = ridge.fit([episode])
    x = np.concatenate([ridge.features(b) for b in episode])
    y = np.concatenate([ridge.residual_targets(b)[0] for b in episode])
    d = np.sqrt(1.0) * np.eye(x.shape[1])
    d[-1, -1] = 0.0
    w, *_ = np.linalg.lstsq(np.concatenate([x, d]), np.concatenate([y, np.zeros((x.shape[1], y.shape[1]))]), rcond=None)
    np.testing.assert_allclose(fitted.weights, w, atol=1e-9)
    eq = ridge.NormalEquations()
    for b in episode:
        eq.add(b)
    np.testing.assert_allclose(ridge.column_sse(w, eq), np.sum((y - x @ w) ** 2, axis=0), rtol=1e-9)


def test_lambda_is_chosen_on_the_validation_slice_of_the_training_episodes():
    rng = np.random.default_rng(1)
    episodes = []
    for _ in range(5):  # 5 training episodes: the last one (20%) is the validation slice
        hist = rng.normal(size=(16, 2, 1))
        fut = hist[:, -1:, :] + 0.5 * hist[:, :1, :] + 0.3 * rng.normal(size=(16, 1, 1))
        episodes.append([_batch(hist, fut)])
    fitted = ridge.fit(episodes)
    assert fitted.chosen_by == "validation" and fitted.validation_episodes == 1 and fitted.validation_windows == 16
    fit_x = np.concatenate([ridge.features(e[0]) for e in episodes[:4]])
    fit_y = np.concatenate([ridge.residual_targets(e[0])[0] for e in episodes[:4]])
    val_x, val_y = ridge.features(episodes[4][0]), ridge.residual_targets(episodes[4][0])[0]
    sse = {lam: np.sum((val_y - val_x @ ridge.solve(fit_x.T @ fit_x, fit_x.T @ fit_y, lam)) ** 2)
           for lam in ridge.RidgeConfig().lambdas}
    assert fitted.lambdas["ft"] == min(sse, key=sse.get)


def test_masked_channels_contribute_nothing_and_are_not_scored():
    rng = np.random.default_rng(2)
    hist, fut = rng.normal(size=(24, 3, 2)), rng.normal(size=(24, 4, 2))
    fut[:, :, 0] += hist[:, -1:, 0]
    clean = [_batch(np.where([True, False], hist, 0.0), np.where([True, False], fut, 0.0), ft_mask=[True, False])]
    garbage = [_batch(np.where([True, False], hist, 1e3 * rng.normal(size=hist.shape)),
                      np.where([True, False], fut, -1e3), ft_mask=[True, False], joint=77.0, effort=-5.0)]
    a, b = ridge.fit([clean]), ridge.fit([garbage])
    np.testing.assert_allclose(a.weights, b.weights, atol=1e-12)
    # Windows past the episode end: future steps masked, never scored; a fit uses complete windows only.
    tail = np.ones((24, 4), bool)
    tail[-3:, 2:] = False
    scored = [_batch(hist, fut, ft_mask=[True, False], future_mask=tail, joint=3.0)]
    sums_a = offline.reference_stage1_sums(a.predict, scored)
    sums_b = offline.reference_stage1_sums(b.predict, [dict(scored[0], ft_history=np.where(
        [True, False], hist, -9.0).astype(np.float32), future_ft=np.where([True, False], fut, 9.0).astype(np.float32))])
    assert sums_a["ft"][1] == 24 * 4 - 3 * 2 and sums_a["effort"][1] == 0 and sums_a["displacement"][1] == 0
    assert sums_a["ft"][0] == pytest.approx(sums_b["ft"][0], rel=1e-6)
    assert ridge.fit([[scored[0]]]).fit_windows == 21


def test_with_reference_adds_the_ridge_columns_and_checks_the_elements():
    table = {"ft": {"mse": 0.5, "persistence_mse": 2.0, "relative_reduction": 0.75, "count": 10.0}}
    out = offline.with_reference(table, "ridge", {"ft": (10.0, 10.0)})
    assert out["ft"]["ridge_mse"] == 1.0 and out["ft"]["ridge_relative_reduction"] == 0.5
    assert out["ft"]["relative_reduction"] == 0.75
    with pytest.raises(ValueError, match="scored 9 elements"):
        offline.with_reference(table, "ridge", {"ft": (10.0, 9.0)})
