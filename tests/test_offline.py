"""Offline metrics (issue 9): action MSE/L1 with masks, Stage-1 error vs persistence, Wilson intervals
against published values, success tables, and the PNG plots."""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest
from psr_eval import offline, plots
from test_heldout import shallow_vla
from test_psr_vla import make_inputs

from psr_jax import heldout
from psr_jax.decoder import Predictions
from psr_jax.methods import get_method
from psr_jax.psr_vla import PSRVLA


def _action_example():
    """B=2, k=3, A=2; only dim 0 is in the action mask; example 0 has 2 valid steps, example 1 one."""
    actions = np.array([[[1, 2], [3, 4], [5, 6]], [[-1, 0], [2, -2], [7, np.nan]]], np.float32)
    action_mask = np.array([True, False])
    pad = np.array([[True, True, False], [True, False, False]])
    return actions, action_mask, pad


def test_action_errors_hand_computed():
    actions, action_mask, pad = _action_example()
    # Valid targets: 1, 3 (example 0) and -1 (example 1); the NaN sits in an invalid entry.
    s = heldout.action_error_sums(np.full(actions.shape, 0.5, np.float32), actions, action_mask, pad)
    # errors 0.5-1, 0.5-3, 0.5+1 = -0.5, -2.5, 1.5
    assert (s.se, s.ae, s.count) == (0.25 + 6.25 + 2.25, 0.5 + 2.5 + 1.5, 3.0)
    assert s.mse == pytest.approx(8.75 / 3) and s.l1 == pytest.approx(4.5 / 3)
    # A per-example action mask [B, A] selects per example.
    per_example = np.array([[True, False], [False, True]])
    s2 = heldout.action_error_sums(np.zeros_like(actions), actions, per_example, pad)
    assert (s2.se, s2.ae, s2.count) == (1.0 + 9.0 + 0.0, 4.0, 3.0)  # 1, 3 and dim 1 of example 1: 0
    # Batches are summed, then divided once (not a mean of per-batch MSEs).
    total = s + heldout.ErrorSums(se=4.0, ae=2.0, count=1.0)
    assert total.mse == pytest.approx((8.75 + 4.0) / 4) and total.l1 == pytest.approx((4.5 + 2.0) / 4)
    assert math.isnan(heldout.ErrorSums().mse)
    with pytest.raises(ValueError, match="action_pad_mask: expected shape \\[2, 3\\], got \\[2, 2\\]"):
        heldout.action_error_sums(actions, actions, action_mask, pad[:, :2])


def test_raw_channel_errors_hand_computed():
    """Per channel over the valid steps only (every channel counts: the raw layout has no action mask)."""
    actions, _, pad = _action_example()
    target = np.nan_to_num(actions)
    se, count = heldout.raw_channel_se(np.zeros_like(target), target, pad)
    # Valid steps: (0, 0), (0, 1), (1, 0) -> channel 0: 1 + 9 + 1 = 11, channel 1: 4 + 16 + 0 = 20.
    assert se.tolist() == [11.0, 20.0] and count == 3.0
    with pytest.raises(ValueError, match="target: expected shape \\[2, 3, 2\\], got \\[2, 3, 1\\]"):
        heldout.raw_channel_se(target, target[..., :1], pad)


def test_stage1_against_persistence_hand_computed():
    """B=1, p=2, one F/T and one effort channel, A=2; step 1 and displacement dim 1 are masked out."""
    history = {
        "ft_history": np.array([[[0.0], [2.0]]], np.float32),  # last observed F/T = 2
        "joint_effort_history": np.array([[[1.0], [1.0]]], np.float32),  # last observed effort = 1
        "history_mask": np.array([[True, True]]),
    }
    targets = {
        "future_ft": np.array([[[3.0], [5.0]]], np.float32),
        "future_effort": np.array([[[2.0], [9.0]]], np.float32),
        "future_mask": np.array([[True, False]]),
        "displacement": np.array([[1.0, 7.0]], np.float32),
        "displacement_mask": np.array([[True, False]]),
        "displacement_zero": np.array([[0.0, 0.0]], np.float32),  # normalize(0); here 0
    }
    pred = Predictions(
        future_ft=np.array([[[2.5], [100.0]]], np.float32),
        future_effort=np.zeros((1, 2, 1), np.float32),
        displacement=np.array([[0.5, 0.0]], np.float32),
    )
    table = heldout.stage1_error_sums(pred, targets, history).table()
    assert table["ft"] == {"mse": 0.25, "persistence_mse": 1.0, "relative_reduction": 0.75, "count": 1.0}
    assert table["effort"] == {"mse": 4.0, "persistence_mse": 1.0, "relative_reduction": -3.0, "count": 1.0}
    assert table["displacement"] == {"mse": 0.25, "persistence_mse": 1.0, "relative_reduction": 0.75, "count": 1.0}
    # Two batches pool their sums.
    both = (heldout.stage1_error_sums(pred, targets, history) + heldout.stage1_error_sums(pred, targets, history)).table()
    assert both["ft"]["count"] == 2.0 and both["ft"]["mse"] == 0.25
    # Persistence's zero displacement is normalize(0) (targets["displacement_zero"]), not a literal 0.
    shifted = heldout.stage1_error_sums(pred, {**targets, "displacement_zero": np.array([[0.5, 3.0]], np.float32)},
                                        history).table()
    assert shifted["displacement"]["persistence_mse"] == 0.25


def test_evaluate_stage1_scores_only_the_channels_training_scores(monkeypatch):
    """A batch whose task masks its second F/T and effort channel (an idle arm, `ft_mask` / `effort_mask`):
    `psr eval stage1` counts the first channel only, as the training's held-out rows do (the masked
    channel's error of 100 would otherwise dominate)."""
    batch = {
        "ft_history": np.array([[[1.0, 0.0]]], np.float32), "joint_effort_history": np.array([[[1.0, 0.0]]], np.float32),
        "history_mask": np.array([[True]]),
        "future_ft": np.array([[[3.0, 10.0]]], np.float32), "future_effort": np.array([[[2.0, 10.0]]], np.float32),
        "future_mask": np.array([[True]]), "displacement": np.array([[1.0]], np.float32),
        "displacement_mask": np.array([[True]]), "displacement_zero": np.array([[0.0]], np.float32),
        "ft_mask": np.array([[True, False]]), "effort_mask": np.array([[True, False]]),
    }
    zeros = Predictions(future_ft=np.zeros((1, 1, 2), np.float32), future_effort=np.zeros((1, 1, 2), np.float32),
                        displacement=np.zeros((1, 1), np.float32))
    monkeypatch.setattr(heldout, "stage1_predictions", lambda model, params, obs, sensors: zeros)
    table, _ = offline.evaluate_stage1(None, None, [batch], inputs=lambda b: (None, None))
    # ft: (3 - 0)^2 = 9 against persistence (3 - 1)^2 = 4; effort: 4 against 1; one element each.
    assert table["ft"] == {"mse": 9.0, "persistence_mse": 4.0, "relative_reduction": -1.25, "count": 1.0}
    assert table["effort"] == {"mse": 4.0, "persistence_mse": 1.0, "relative_reduction": -3.0, "count": 1.0}


@pytest.mark.parametrize(
    "successes, trials, lo, hi",
    [
        # n = 20 (score interval, z = 1.96): 0/20 -> [0, 3.8416/23.8416]; 10/20 -> 0.5 -/+ 0.2007.
        (0, 20, 0.0, 0.1611),
        (10, 20, 0.2993, 0.7007),
        (20, 20, 0.8389, 1.0),
        # The paper's pooled 120-trial intervals (Results): pi0.5, ForceVLA-, ForceVLA2-pi0.5, PSR-VLA.
        (74, 120, 0.527, 0.699),
        (83, 120, 0.604, 0.767),
        (87, 120, 0.639, 0.797),
        (110, 120, 0.853, 0.954),
    ],
)
def test_wilson_known_values(successes, trials, lo, hi):
    cell = offline.success_cell(successes, trials)
    digits = 4 if trials == 20 else 3
    assert [round(x, digits) for x in cell["wilson95"]] == [lo, hi]
    assert cell["success_rate"] == successes / trials


def test_success_table_and_separation():
    table = offline.success_table({"pi05": {"a": (2, 20), "b": (4, 20)}, "psr_vla": {"a": (19, 20), "b": (18, 20)}})
    assert table["pi05"]["overall"]["successes"] == 6 and table["pi05"]["overall"]["trials"] == 40
    assert not offline.intervals_overlap(table["pi05"]["overall"], table["psr_vla"]["overall"])
    assert offline.intervals_overlap(offline.success_cell(10, 20), offline.success_cell(12, 20))


def test_plots_written(tmp_path):
    rng = np.random.default_rng(0)
    measured, predicted = rng.normal(size=(10, 6)), rng.normal(size=(10, 6))
    valid = np.arange(10) < 8
    paths = [
        plots.plot_forecast(tmp_path / "ft.png", measured, predicted, fps=30, unit="N", title="F/T", valid=valid),
        plots.plot_success_rates(tmp_path / "success.png", offline.success_table(
            {"pi05": {"plug_insertion": (10, 20)}, "psr_vla": {"plug_insertion": (17, 20)}})),
        plots.plot_ablations(tmp_path / "ablations.png", {
            "psr_vla": {"plug_insertion": {"mse": 0.1, "l1": 0.2}}, "no_stage1": {"plug_insertion": {"mse": 0.2, "l1": 0.3}}}),
    ]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000, p
    with pytest.raises(ValueError, match="must both be \\[p, C\\]"):
        plots.plot_forecast(tmp_path / "bad.png", measured, predicted[:, :2], fps=30, unit="N", title="x")


def test_stage1_window_plots(tmp_path):
    """Physical units through the task's openpi stats: two files per window, `max_windows` windows."""
    from openpi_bridge.norm_stats import NormStats

    p, c_ft, c_eff = 5, 12, 20
    rng = np.random.default_rng(1)
    batch = {"future_ft": rng.uniform(-1, 1, (2, p, c_ft)).astype(np.float32),
             "future_effort": rng.uniform(-1, 1, (2, p, c_eff)).astype(np.float32),
             "future_mask": np.array([[True] * p, [True] * 3 + [False] * 2])}
    pred = Predictions(future_ft=np.zeros((2, p, c_ft), np.float32), future_effort=np.zeros((2, p, c_eff), np.float32),
                       displacement=np.zeros((2, 4), np.float32))
    stats = {k: NormStats(mean=np.zeros(c), std=np.ones(c), q01=-np.full(c, 10.0), q99=np.full(c, 10.0))
             for k, c in (("ft", c_ft), ("joint_effort", c_eff))}
    paths = plots.plot_stage1_windows(tmp_path, [(batch, pred)], stats, fps=30, max_windows=3)
    assert [q.name for q in paths] == ["stage1_window0_ft.png", "stage1_window0_effort.png",
                                       "stage1_window1_ft.png", "stage1_window1_effort.png"]
    assert all(q.stat().st_size > 1000 for q in paths)
    # openpi's inverse quantile map: -1 -> q01, 1 -> q99 (+1e-6 of the range).
    two = NormStats(mean=np.zeros(2), std=np.ones(2), q01=np.array([-10.0, 0.0]), q99=np.array([10.0, 4.0]))
    np.testing.assert_allclose(plots.unnormalize(np.array([-1.0, 1.0]), two, "ft"), [-10.0, 4.0], atol=1e-4)


class _ZeroModel:
    """A model whose sampled chunk is all zeros (of the given shape)."""

    def __init__(self, shape):
        self.shape = shape

    def sample_actions(self, params, rng, obs, sensors, *, num_steps):
        return jax.numpy.zeros(self.shape)


def test_evaluate_actions_is_reproducible(random_params):
    """Two runs with the same seed agree exactly; the zero action's error is the masked target energy."""
    vla = shallow_vla()  # two layers deep, parameters drawn by numpy: reproducibility depends on neither
    obs, sensors, _, actions = make_inputs(PSRVLA(vla, remat=False))
    model = get_method("pi05", vla, remat=False)
    params = random_params(model.abstract_params(), 0, scale=0.05)
    pad = np.array([[True, True, True, False], [True, True, False, False]])
    mask = np.array([True] * 5 + [False] * 3)
    batch = {"actions": actions, "action_mask": mask, "action_pad_mask": pad, "obs": obs, "sensors": sensors}
    inputs = lambda b: (b["obs"], b["sensors"])  # noqa: E731  (one function: every call below shares one program)
    run = lambda seed: offline.evaluate_actions(model, params, [batch, batch], seed=seed, num_steps=2,  # noqa: E731
                                                inputs=inputs)
    a, b = run(0), run(0)
    assert a == b and a["batches"] == 2
    valid = mask[None, None, :] & pad[:, :, None]
    assert a["zero_action"]["count"] == 2 * valid.sum()
    assert a["zero_action"]["mse"] == pytest.approx(float(np.sum(np.where(valid, actions, 0.0) ** 2) / valid.sum()), rel=1e-6)
    assert a["model"]["mse"] != run(1)["model"]["mse"]  # the seed is the flow noise
    assert "raw" not in a
    # In raw units (an affine to_raw, here 3 channels scaled by 2, 4, 0.5): per channel rmse = scale x the
    # normalized rmse over the valid steps, which the zero action's error pins down exactly.
    scale = np.array([2.0, 4.0, 0.5])
    raw = offline.evaluate_actions(model, params, [batch, batch], seed=0, num_steps=2, inputs=inputs,
                                   to_raw=lambda x, b: np.asarray(x)[..., :3] * scale + 1.0)
    assert raw["model"] == a["model"] and raw["raw"]["count"] == 2 * pad.sum()
    zero_raw = offline.evaluate_actions(_ZeroModel(np.shape(actions)), params, [batch, batch], seed=0, num_steps=2,
                                        inputs=inputs,
                                        to_raw=lambda x, b: np.asarray(x)[..., :3] * scale + 1.0)
    steps = pad[:, :, None]
    want = scale * np.sqrt(np.sum(np.where(steps, np.asarray(actions)[..., :3], 0.0) ** 2, axis=(0, 1)) / pad.sum())
    np.testing.assert_allclose(zero_raw["raw"]["rmse"], want, rtol=1e-6)


def test_report_tables():
    from psr_eval import report

    table = offline.success_table({"pi05": {"plug_insertion": (10, 20)}, "psr_vla": {"plug_insertion": (20, 20)}})
    md = report.table_i(table)
    assert md.splitlines()[0] == "| method | plug_insertion | overall |"
    assert "| pi05 | 10/20 (50.0%, 29.9–70.1) | 10/20 (50.0%, 29.9–70.1) |" in md
    assert "20/20 (100.0%, 83.9–100.0)" in md
    assert report.separations(table) == [
        "pi05 vs psr_vla (overall): 10/20 (50.0%, 29.9–70.1) vs 20/20 (100.0%, 83.9–100.0): intervals do not overlap (separated)"
    ]
    md2 = report.table_ii({"psr_vla": {"t": {"mse": 0.1, "l1": 0.25}}, "no_stage1": {"t": {"mse": 0.2, "l1": 0.3}}})
    assert md2.splitlines()[0] == "| ablation | t MSE | t L1 |" and "| no_stage1 | 0.2000 | 0.3000 |" in md2
    s1 = {t: {"mse": 0.25, "persistence_mse": 1.0, "relative_reduction": 0.75} for t in heldout.TARGETS}
    assert "| t | ft | 0.2500 | 1.0000 | +75.0% | — | — |" in report.stage1_table({"t": s1})
    s1 = {t: {**row, "ridge_mse": 0.5, "ridge_relative_reduction": 0.5} for t, row in s1.items()}
    assert "| t | ft | 0.2500 | 1.0000 | +75.0% | 0.5000 | +50.0% |" in report.stage1_table({"t": s1})
