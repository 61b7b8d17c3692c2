"""`psr_eval.sim.action_noise.ActionNoise` (a task's error budget) and `psr sim eval --action-noise`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from psr_eval.programs import cli
from psr_eval.sim.action_noise import ARM_CHANNELS, ActionNoise
from psr_eval.sim.env import EpisodeInfo


class Marked:
    """Chunks of k zero targets; counts its calls and the observations it was shown."""

    name = "marked"

    def __init__(self, k: int):
        self.k, self.calls, self.seen, self.resets = k, 0, 0, 0

    def reset(self, episode):
        self.resets += 1

    def infer(self, observation):
        self.calls += 1
        return {"actions": np.zeros((self.k, 14)), "extra": "kept"}

    def observe(self, observation):
        self.seen += 1


def _episode(seed: int) -> EpisodeInfo:
    return EpisodeInfo("plug_insertion", seed, "insert", None)


def test_arm_channels_are_the_twelve_arm_joints():
    assert ARM_CHANNELS == (0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12)  # 6 and 13 are the grippers


def test_one_offset_per_period_on_the_arm_joints_only():
    """One-step policy (the scripted expert's shape), period 3: steps 0-2 share one draw, 3-5 the next."""
    noisy = ActionNoise(Marked(1), 0.01, period=3)
    noisy.reset(_episode(5))
    rows = [noisy.infer({})["actions"][0] for _ in range(7)]
    assert all(np.array_equal(rows[0], r) for r in rows[1:3]) and all(np.array_equal(rows[3], r) for r in rows[4:6])
    assert not np.array_equal(rows[0], rows[3]) and not np.array_equal(rows[3], rows[6])
    arm = np.stack(rows)[:, list(ARM_CHANNELS)]
    assert np.all(arm != 0) and np.all(np.stack(rows)[:, [6, 13]] == 0)
    # The draw of period p is N(0, sigma^2) from default_rng([seed, 7, p]): a function of seed and period alone.
    want = np.random.default_rng([5, 7, 1]).normal(0.0, 0.01, 12)
    np.testing.assert_allclose(rows[4][list(ARM_CHANNELS)], want.astype(np.float32), rtol=1e-6)
    again = ActionNoise(Marked(1), 0.01, period=3)
    again.reset(_episode(5))
    assert np.array_equal(again.infer({})["actions"], rows[0][None])
    other = ActionNoise(Marked(1), 0.01, period=3)
    other.reset(_episode(6))
    assert not np.array_equal(other.infer({})["actions"], rows[0][None])


def test_a_chunk_gets_the_offsets_of_the_steps_it_will_run_at():
    """k = 4, period 2: a chunk requested at step 0 spans periods 0 and 1; queued steps are counted by
    observe, so the next chunk (step 4) starts in period 2."""
    base = Marked(4)
    noisy = ActionNoise(base, 0.02, period=2)
    noisy.reset(_episode(1))
    first = noisy.infer({})
    assert first["extra"] == "kept" and first["actions"].dtype == np.float32 and base.resets == 1
    a = first["actions"]
    assert np.array_equal(a[0], a[1]) and np.array_equal(a[2], a[3]) and not np.array_equal(a[1], a[2])
    for _ in range(3):
        noisy.observe({})
    assert base.seen == 3
    b = noisy.infer({})["actions"]
    np.testing.assert_array_equal(b[0], noisy.offset(4).astype(np.float32))
    assert not np.array_equal(b[0], a[2])


def test_zero_sigma_is_the_policy_itself_and_bad_arguments_are_named():
    noisy = ActionNoise(Marked(2), 0.0, period=1)
    noisy.reset(_episode(0))
    assert np.array_equal(noisy.infer({})["actions"], np.zeros((2, 14), np.float32))
    assert noisy.name == "marked+noise0mrad"
    with pytest.raises(ValueError, match="sigma"):
        ActionNoise(Marked(1), -0.1, period=1)
    with pytest.raises(ValueError, match="period"):
        ActionNoise(Marked(1), 0.1, period=0)
    with pytest.raises(RuntimeError, match="reset"):
        ActionNoise(Marked(1), 0.1, period=1).infer({})


def test_cli_action_noise(tmp_path, capsys):
    """The expert that seats the plug on seed 4 (see test_sim_evaluate) drives it into the socket past its
    sustained-force limit with a 50 mrad target error (the redesigned task tolerates ~10 mrad, see README)."""
    out = tmp_path / "noisy.json"
    args = ["sim", "eval", "--task", "plug_insertion", "--policy", "scripted", "--episodes", "1", "--seed", "4",
            "--replan-interval", "5"]
    assert cli.main([*args, "--action-noise", "0.05", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["policy"] == "scripted+noise50mrad" and res["success_rate"] == 0.0
    assert res["trials"][0]["failure"].startswith("sustained force")
    assert cli.main([*args, "--action-noise", "0", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["success_rate"] == 1.0
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main([*args, "--action-noise", "-1"])
    assert e.value.code == 2 and "--action-noise: expected a finite number >= 0, got '-1'" in capsys.readouterr().err
