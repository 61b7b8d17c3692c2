"""psr_jax.heldout (issue 20 item 2): the held-out metrics' one home. Hand-computed sums of the pure
functions on tiny arrays, and training's `eval/` rows equal to `psr eval`'s numbers on the same windows."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest
from psr_eval import offline
from psr_train import evaluation
from test_psr_vla import make_inputs, small_pi05

from psr_jax import heldout
from psr_jax.decoder import Predictions
from psr_jax.psr_vla import PSRVLA, tiny_config_for


def _stage1_example():
    """B=2, p=3, one F/T channel, two effort channels, A=2.

    Example 0: all 3 steps valid, both effort channels, displacement dim 0 only.
    Example 1: steps 0-1 valid (step 2 past the episode end), effort channel 1 masked (an idle arm),
    displacement dims 0 and 1. History h=2; example 1's last frame is masked, so persistence repeats its
    first frame."""
    history = {
        "ft_history": np.array([[[0.0], [1.0]], [[2.0], [50.0]]], np.float32),
        "joint_effort_history": np.array([[[0.0, 0.0], [1.0, -1.0]], [[3.0, 7.0], [60.0, 60.0]]], np.float32),
        "history_mask": np.array([[True, True], [True, False]]),
    }
    targets = {
        "future_ft": np.array([[[1.0], [2.0], [3.0]], [[2.0], [4.0], [99.0]]], np.float32),
        "future_effort": np.array([[[1.0, -1.0], [2.0, 0.0], [1.0, -1.0]],
                                   [[4.0, 100.0], [3.0, 100.0], [99.0, 99.0]]], np.float32),
        "future_mask": np.array([[True, True, True], [True, True, False]]),
        "displacement": np.array([[2.0, 9.0], [1.0, -1.0]], np.float32),
        "displacement_mask": np.array([[True, False], [True, True]]),
        "displacement_zero": np.array([[0.5, 0.5], [0.5, 0.5]], np.float32),
        "ft_mask": np.array([[True], [True]]),
        "effort_mask": np.array([[True, True], [True, False]]),
    }
    pred = Predictions(
        future_ft=np.array([[[1.0], [1.0], [1.0]], [[3.0], [3.0], [-7.0]]], np.float32),
        future_effort=np.zeros((2, 3, 2), np.float32),
        displacement=np.array([[1.0, 0.0], [0.0, 0.0]], np.float32),
    )
    return pred, targets, history


def test_stage1_sums_against_persistence_hand_computed():
    pred, targets, history = _stage1_example()
    sums = heldout.stage1_error_sums(pred, targets, history).sums
    # F/T, valid (example, step): (0, 0..2), (1, 0..1). Model errors 0, -1, -2 | 1, -1 -> 0+1+4+1+1 = 7.
    # Persistence repeats 1 (example 0) and 2 (example 1, its last *valid* frame): 0, 1, 2 | 0, 2 -> 0+1+4+0+4 = 9.
    assert tuple(float(x) for x in sums["ft"]) == (7.0, 9.0, 5.0)
    # Effort, example 0 both channels x 3 steps, example 1 channel 0 x 2 steps (channel 1's 100s never count).
    # Model (zeros): 1+1+4+0+1+1 | 16+9 = 33. Persistence (1, -1) | (3, .): 0+0+1+1+0+0 | 1+0 = 3.
    assert tuple(float(x) for x in sums["effort"]) == (33.0, 3.0, 8.0)
    # Displacement, dims (0, 0), (1, 0), (1, 1): model 1, 1, -1 -> 3; persistence normalize(0) = 0.5:
    # 1.5, 0.5, -1.5 -> 2.25 + 0.25 + 2.25 = 4.75.
    assert tuple(float(x) for x in sums["displacement"]) == (3.0, 4.75, 3.0)
    table = heldout.Stage1Sums(sums).table()
    assert table["ft"] == {"mse": 7 / 5, "persistence_mse": 9 / 5, "relative_reduction": 1 - (7 / 5) / (9 / 5),
                           "count": 5.0}
    # The jitted program gives the same sums.
    jitted = jax.jit(heldout.stage1_error_sums)(pred, targets, history).sums
    assert {t: tuple(map(float, s)) for t, s in jitted.items()} == {t: tuple(map(float, s)) for t, s in sums.items()}


def test_sums_add_elementwise_and_count_zero_is_nan():
    assert heldout.ErrorSums(1.0, 2.0, 3.0) + (1.0, 1.0, 1.0) == (2.0, 3.0, 4.0)
    assert heldout.TargetSums(1.0, 2.0, 3.0) + heldout.TargetSums(1.0, 1.0, 1.0) == (2.0, 3.0, 4.0)
    e = heldout.ErrorSums(6.0, 3.0, 4.0)
    assert (e.mse, e.l1, e.to_json()) == (1.5, 0.75, {"mse": 1.5, "l1": 0.75, "count": 4.0})
    assert math.isnan(heldout.ErrorSums().mse) and math.isnan(heldout.ErrorSums().l1)
    table = (heldout.Stage1Sums() + heldout.Stage1Sums()).table()
    assert all(math.isnan(table[t]["mse"]) and table[t]["count"] == 0.0 for t in heldout.TARGETS)


def test_action_errors_hand_computed_eager_and_jitted():
    """B=2, k=2, A=2: dim 1 is outside the action mask; example 1's step 1 is past the episode end."""
    batch = {"actions": np.array([[[1.0, 5.0], [2.0, 5.0]], [[-1.0, 5.0], [np.nan, 5.0]]], np.float32),
             "action_mask": np.array([True, False]), "action_pad_mask": np.array([[True, True], [True, False]])}
    pred = np.array([[[0.0, 0.0], [4.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]], np.float32)
    # valid errors -1, 2, 2 -> SE 9, AE 5, count 3 (the NaN sits in an invalid entry)
    assert tuple(float(x) for x in heldout.action_errors(pred, batch)) == (9.0, 5.0, 3.0)
    assert tuple(float(x) for x in jax.jit(heldout.action_errors)(pred, batch)) == (9.0, 5.0, 3.0)
    per_example = {**batch, "action_mask": np.array([[True, False], [True, False]])}  # [B, A]: the same dims
    assert tuple(float(x) for x in heldout.action_errors(pred, per_example)) == (9.0, 5.0, 3.0)
    with pytest.raises(ValueError, match="action_mask: expected shape \\[2, 2\\], got \\[3, 2\\]"):
        heldout.action_errors(pred, {**batch, "action_mask": np.ones((3, 2), bool)})


def test_batch_keys_fold_in_the_batch_index():
    key = jax.random.key(7)
    pairs = list(heldout.batch_keys(key, ["a", "b", "c"]))
    assert [b for _, b in pairs] == ["a", "b", "c"]
    for i, (k, _) in enumerate(pairs):
        assert (jax.random.key_data(k) == jax.random.key_data(jax.random.fold_in(key, i))).all()


# ------------------------------------------------------------------------------------------ both drivers


def _batch(model, seed: int) -> dict:
    """A loader-style batch (schema keys) of the small PSR-VLA: random inputs, masked actions and targets."""
    obs, sensors, targets, actions = make_inputs(model, seed)
    fields = ("images", "image_masks", "state", "tokenized_prompt", "tokenized_prompt_mask")
    return {**{k: getattr(obs, k) for k in fields},
            **{k: v for k, v in dataclasses.asdict(sensors).items() if v is not None}, **targets,
            "future_mask": np.array([[True] * 4, [True] * 2 + [False] * 2]),
            "displacement_zero": np.full(targets["displacement"].shape, 0.25, np.float32),
            "actions": actions, "action_mask": np.array([[True] * 5 + [False] * 3] * 2),
            "action_pad_mask": np.array([[True, True, True, False], [True, True, False, False]])}


def shallow_vla():
    """test_psr_vla's small PSR-VLA config two layers deep (two PSR levels, one injection after each layer):
    the drivers' numbers do not depend on the depth, and its programs compile in a fraction of the time."""
    pi05 = small_pi05()
    return tiny_config_for(pi05.replace(paligemma=dataclasses.replace(pi05.paligemma, depth=2),
                                        action_expert=dataclasses.replace(pi05.action_expert, depth=2)))


@pytest.fixture(scope="module")
def small(random_params):
    """The shallow small PSR-VLA with parameters drawn by numpy (conftest's `random_params`; the injections'
    output projections non-zero, so the PSR path acts): whether the drivers agree holds for any parameters,
    and no init program is compiled."""
    model = PSRVLA(shallow_vla(), remat=False)
    return model, random_params(model.abstract_params(), 0, scale=0.05), [_batch(model, 0), _batch(model, 1)]


def test_training_rows_equal_psr_eval_stage1(small):
    model, params, batches = small
    rows = evaluation.stage1_heldout(jax.jit(evaluation.make_stage1_eval(model)), params, batches)
    table, kept = offline.evaluate_stage1(model, params, batches, keep=1)
    assert len(kept) == 1
    for t in heldout.TARGETS:
        assert rows[f"eval/{t}/count"] == table[t]["count"] > 0
        assert rows[f"eval/{t}/mse"] == table[t]["mse"] and rows[f"eval/{t}/persistence_mse"] == table[t]["persistence_mse"]
        assert table[t]["relative_reduction"] == pytest.approx(1 - rows[f"eval/{t}/ratio"], rel=1e-12)
    assert rows["eval/ft/count"] == 2 * 6 * 12  # 2 batches x (4 + 2) valid steps x 12 F/T channels


def test_training_rows_equal_psr_eval_actions(small):
    model, params, batches = small
    rows = evaluation.stage2_heldout(jax.jit(evaluation.make_stage2_eval(model, 2)), params, batches, jax.random.key(3))
    res = offline.evaluate_actions(model, params, batches, seed=3, num_steps=2)
    assert rows == {"eval/action_mse": res["model"]["mse"], "eval/action_l1": res["model"]["l1"],
                    "eval/zero_action_mse": res["zero_action"]["mse"], "eval/zero_action_l1": res["zero_action"]["l1"],
                    "eval/count": res["model"]["count"]}
    assert rows["eval/count"] == 2 * 5 * (3 + 2)  # 2 batches x 5 action-mask dims x the steps inside the episodes
    assert offline.evaluate_actions(model, params, batches, seed=4, num_steps=2)["model"] != res["model"]  # the noise
