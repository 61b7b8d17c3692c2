"""Closed-loop evaluator (Wilson interval, replan interval, results JSON) and the `psr sim` CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from psr_eval.programs import cli
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import evaluate, rollout, wilson_interval
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.generate import expert_episodes


@pytest.mark.parametrize(
    ("successes", "trials", "lo", "hi"),
    [
        # By hand, z = 1.959964, z^2 = 3.841459. 8/10: p = 0.8, z^2/n = 0.3841459, denominator 1.3841459,
        # centre = (0.8 + 0.1920729) / 1.3841459 = 0.716740, half = z sqrt(0.016 + 0.0096036) / 1.3841459
        # = 1.959964 * 0.1600113 / 1.3841459 = 0.226578 -> [0.490162, 0.943318].
        (8, 10, 0.490162, 0.943318),
        # 0/10: centre = half = 0.1920729 / 1.3841459 = 0.138766 -> [0, 0.277533].
        (0, 10, 0.0, 0.277533),
        # 10/10: the mirror image -> [1 - 0.277533, 1].
        (10, 10, 0.722467, 1.0),
        # 50/50: lower = 1 / (1 + 3.841459 / 50) = 0.928652.
        (50, 50, 0.928652, 1.0),
        # 45/50: p = 0.9, denominator 1.0768292, centre = (0.9 + 0.0384146) / 1.0768292 = 0.871461,
        # half = z sqrt(0.0018 + 0.00038415) / 1.0768292 = 0.0850639 -> [0.786397, 0.956525].
        (45, 50, 0.786397, 0.956525),
    ],
)
def test_wilson_interval_against_hand_computed_values(successes, trials, lo, hi):
    got = wilson_interval(successes, trials)
    assert got == pytest.approx((lo, hi), abs=2e-6)


def test_wilson_interval_rejects_bad_counts():
    with pytest.raises(ValueError, match="trials"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(11, 10)


class ChunkPolicy:
    """Returns chunks of `k` hold-still actions, each marked in the (empty) left gripper channel with
    (call index, position in chunk), so the executed sequence can be checked."""

    def __init__(self, k: int):
        self.k, self.calls = k, 0

    def infer(self, observation):
        assert "prompt" in observation
        chunk = np.tile(observation["joint_state"].astype(np.float64), (self.k, 1))
        chunk[:, 6] = 100.0 * self.calls + np.arange(self.k)
        self.calls += 1
        return {"actions": chunk}


@pytest.fixture(scope="module")
def short_env():
    with SimEnv("plug_insertion", SimConfig(render=False, max_steps=13)) as env:
        yield env


@pytest.mark.parametrize(("chunk", "replan", "calls"), [(5, 3, 5), (5, 7, 3), (5, 1, 13), (1, 4, 13)])
def test_replan_interval_is_honoured(short_env, chunk, replan, calls):
    policy = ChunkPolicy(chunk)
    trial, rec = rollout(short_env, policy, 0, replan_interval=replan, record=True)
    assert trial.steps == 13 and trial.failure == "timeout"
    assert trial.infer_calls == policy.calls == calls
    used = min(replan, chunk)  # a chunk shorter than the interval is executed whole
    expected = [100.0 * (t // used) + t % used for t in range(13)]
    np.testing.assert_array_equal([a[6] for a in rec.actions], expected)


def test_evaluator_rejects_malformed_chunks(short_env):
    class Bad:
        def __init__(self, result):
            self.result = result

        def infer(self, observation):
            return self.result

    with pytest.raises(ValueError, match="key 'actions'"):
        rollout(short_env, Bad({"action": np.zeros((1, 14))}), 0)
    with pytest.raises(ValueError, match=r"shape \(k >= 1, 14\), got \(2, 12\)"):
        rollout(short_env, Bad({"actions": np.zeros((2, 12))}), 0)
    with pytest.raises(ValueError, match="NaN"):
        rollout(short_env, Bad({"actions": np.full((1, 14), np.nan)}), 0)
    with pytest.raises(ValueError, match="replan_interval"):
        rollout(short_env, ChunkPolicy(2), 0, replan_interval=0)


def test_evaluate_counts_trials_and_reports_exact_json_keys():
    with SimEnv("plug_insertion", SimConfig(render=False)) as env:
        policy = make_scripted_policy("plug_insertion", "blind", env.kinematics)
        result = evaluate(env, policy, episodes=4, seed=10)
    assert [t.seed for t in result.trials] == [10, 11, 12, 13]
    out = result.to_json()
    assert list(out) == ["task", "policy", "knockout", "success_rate", "wilson95", "trials"]
    assert out["task"] == "plug_insertion" and out["policy"] == "blind" and out["knockout"] == []
    wins = sum(t["success"] for t in out["trials"])
    assert out["success_rate"] == wins / 4
    assert out["wilson95"] == list(wilson_interval(wins, 4))
    assert all(t["failure"] is not None for t in out["trials"] if not t["success"])
    json.dumps(out)  # serializable


def test_cli_eval_writes_the_result_file(tmp_path, capsys):
    out = tmp_path / "res" / "plug.json"
    rc = cli.main(["sim", "eval", "--task", "plug_insertion", "--policy", "scripted", "--episodes", "2",
                   "--seed", "4", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert list(res) == ["task", "policy", "knockout", "success_rate", "wilson95", "trials", "task_version"]
    assert res["policy"] == "scripted" and res["success_rate"] == 1.0 and len(res["trials"]) == 2
    assert res["wilson95"] == pytest.approx([0.342380, 1.0], abs=1e-6)  # 2/2: 1 / (1 + 3.841459 / 2)
    assert "2/2 = 1.000" in capsys.readouterr().out


def test_cli_eval_bad_policy_path_is_a_named_error(tmp_path, capsys):
    rc = cli.main(["sim", "eval", "--task", "board_wiping", "--policy", str(tmp_path), "--episodes", "1"])
    assert rc == 2  # a directory without policy.json, rejected before the scene is built
    assert f"{tmp_path} is not a policy directory: {tmp_path / 'policy.json'} is missing" in capsys.readouterr().err
    rc = cli.main(["sim", "eval", "--task", "board_wiping", "--policy", str(tmp_path / "nope"), "--episodes", "1"])
    assert rc == 2
    assert f"policy directory {tmp_path / 'nope'} does not exist" in capsys.readouterr().err


def test_cli_eval_video(tmp_path):
    # 60 of the blind policy's 300 timeout steps: enough frames for the check below.
    rc = cli.main(["sim", "eval", "--task", "plug_insertion", "--policy", "blind", "--episodes", "1",
                   "--image-size", "24", "--max-steps", "60", "--video", str(tmp_path / "vid")])
    assert rc == 0
    files = sorted(p.name for p in (tmp_path / "vid").iterdir())
    assert files and all(f.startswith("plug_insertion_seed00000_") for f in files)
    npz = [tmp_path / "vid" / f for f in files if f.endswith(".npz")]
    if npz:  # no imageio here: frames as npz (three cameras side by side) + a PNG strip
        with np.load(npz[0]) as z:
            frames = z["frames"]
        assert frames.dtype == np.uint8 and frames.shape[1:] == (24, 72, 3) and len(frames) > 50


def test_cli_generate_writes_a_dataset_that_reads_back(tmp_path):
    from psr_jax.data.rlds import RLDSDataset

    out = tmp_path / "ds"
    rc = cli.main(["sim", "generate", "--task", "plug_insertion", "--episodes", "2", "--out", str(out),
                   "--seed", "1", "--image-size", "24"])
    assert rc == 0
    ds = RLDSDataset(out)
    assert ds.tasks == ("plug_insertion",)
    assert (out / "norm_stats" / "plug_insertion" / "norm_stats.json").exists()
    episodes = list(ds.episodes())
    assert sorted(e.seed for e in episodes) == [1, 2] and all(e.success for e in episodes)
    ep = next(e for e in episodes if e.seed == 1)
    assert ep.images["base_0_rgb"].shape == (ep.num_steps, 24, 24, 3)
    assert ep.ft.shape == (ep.num_steps, 12) and ep.joint_effort.shape == (ep.num_steps, 14)
    assert ep.is_first[0] and ep.is_last[-1] and ep.is_terminal[-1] and ep.reward[-1] == 1.0
    assert ep.language_instruction == "insert the plug into the socket"
    # The stored episode is exactly what the expert did on that seed.
    fresh = next(expert_episodes("plug_insertion", episodes=1, seed=1, image_size=24))
    np.testing.assert_array_equal(ep.action, fresh["steps"]["action"])
    np.testing.assert_array_equal(ep.images["right_wrist_0_rgb"], fresh["steps"]["observation"]["right_wrist_0_rgb"])


def test_rollout_with_temporal_ensembling_executes_acts_weighted_mean(short_env):
    """k = 5, R = 2, m = ln 2 (weights 1, 1/2, 1/4 oldest first): the left-gripper marks 100 c + i of chunk c
    are averaged over the chunks covering each step."""
    from psr_train.temporal_ensemble import EnsembleConfig, EnsembledPolicy

    inner = ChunkPolicy(5)
    trial, rec = rollout(short_env, EnsembledPolicy(inner, EnsembleConfig(math.log(2))), 0, replan_interval=2,
                         record=True)
    assert trial.steps == 13 and trial.infer_calls == inner.calls == 7  # queries at steps 0, 2, ..., 12
    got = [a[6] for a in rec.actions]
    # By hand: step 1: chunk 0 only -> 1; step 2: chunk 0 (mark 2, weight 1), chunk 1 (100, 1/2) -> 52 / 1.5;
    # step 4: chunks 0, 1, 2 (marks 4, 102, 200) -> (4 + 51 + 50) / 1.75 = 60.
    assert got[:2] == [0.0, 1.0]
    np.testing.assert_allclose([got[2], got[4]], [52 / 1.5, 60.0], rtol=1e-6)  # float32 actions
    for s in range(13):  # every step: queries q = 0, 2, ... with q <= s < q + 5, oldest first
        marks = [100.0 * (q // 2) + s - q for q in range(0, s + 1, 2) if s < q + 5]
        w = 0.5 ** np.arange(len(marks))
        np.testing.assert_allclose(got[s], w @ marks / w.sum(), rtol=1e-6)


class DriftPolicy:
    """Moves the right arm's first joint by chunk-dependent offsets (so ensembling changes the trajectory);
    records the joint state it was queried at."""

    seen: list[float] = []

    def reset(self, episode):
        self.calls = 0

    def infer(self, observation):
        DriftPolicy.seen.append(float(observation["joint_state"][7]))
        chunk = np.tile(observation["joint_state"].astype(np.float64), (5, 1))
        chunk[:, 7] += 0.02 * (-1) ** self.calls * np.arange(1, 6)
        self.calls += 1
        return {"actions": chunk}


def test_cli_eval_ensemble_decay_and_a_list_of_replan_intervals(tmp_path, capsys, monkeypatch):
    from psr_eval.sim import cli as sim_cli
    from psr_train.temporal_ensemble import EnsembleConfig

    monkeypatch.setattr(sim_cli, "load_policy", lambda spec, env: DriftPolicy())
    out = tmp_path / "r.json"
    DriftPolicy.seen = []
    rc = cli.main(["sim", "eval", "--task", "plug_insertion", "--policy", "scripted", "--episodes", "1",
                   "--max-steps", "12", "--replan-interval", "2,3", "--ensemble-decay", "0.5", "--out", str(out)])
    assert rc == 0
    via_cli, DriftPolicy.seen = DriftPolicy.seen, []
    res = json.loads(out.read_text())
    assert list(res) == ["task", "policy", "knockout", "replan_intervals", "results", "task_version"]
    assert res["policy"] == "scripted+ensemble0.5" and res["replan_intervals"] == [2, 3]
    assert [r["replan_interval"] for r in res["results"]] == [2, 3]
    assert [r["trials"][0]["infer_calls"] for r in res["results"]] == [6, 4]
    assert list(res["results"][0])[1:] == ["task", "policy", "knockout", "success_rate", "wilson95", "trials",
                                           "task_version"]
    printed = capsys.readouterr().out
    assert "plug_insertion [scripted+ensemble0.5] R=2: 0/1" in printed and " R=3: " in printed
    # The CLI ran the ensembled policy: the states it was queried at are the direct evaluation's, and not
    # those without ensembling.
    with SimEnv("plug_insertion", SimConfig(render=False, max_steps=12)) as env:
        for replan in (2, 3):
            evaluate(env, DriftPolicy(), episodes=1, replan_interval=replan, ensemble=EnsembleConfig(0.5))
        direct, DriftPolicy.seen = DriftPolicy.seen, []
        evaluate(env, DriftPolicy(), episodes=1, replan_interval=2)
        plain = DriftPolicy.seen
    assert via_cli == direct
    assert plain != direct[:6]


def test_cli_eval_a_list_of_replan_intervals_equals_separate_runs(tmp_path):
    common = ["sim", "eval", "--task", "plug_insertion", "--policy", "scripted", "--episodes", "2", "--seed", "3",
              "--max-steps", "60", "--action-noise", "0.01"]
    assert cli.main([*common, "--replan-interval", "1,4", "--out", str(tmp_path / "both.json")]) == 0
    assert cli.main([*common, "--replan-interval", "4", "--out", str(tmp_path / "four.json")]) == 0
    both, four = (json.loads((tmp_path / f).read_text()) for f in ("both.json", "four.json"))
    assert both["results"][1] == {"replan_interval": 4, **four}
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args([*common, "--replan-interval", "2,0"])


@pytest.mark.parametrize("space", ["joint", "tcp_delta"])
def test_hold_keeps_the_tool_tips_at_the_start_pose_and_never_inserts(space):
    """`--policy hold`: the commanded poses never move, so both tool tips stay where the episode started
    (within the arm's millimetre of sag under gravity) and the plug never reaches the socket."""
    with SimEnv("plug_insertion", SimConfig(render=False, max_steps=40, action_space=space)) as env:
        policy = make_scripted_policy("plug_insertion", "hold", env.kinematics, space)
        obs = env.reset(seed=30_000)
        policy.reset(env.episode)
        start = {side: policy.cmd.measured_tcp(side, obs)[0] for side in ("left", "right")}
        for _ in range(30):
            obs = env.step(policy.infer(obs)["actions"][0]).observation
        drift = max(float(np.linalg.norm(policy.cmd.measured_tcp(s, obs)[0] - start[s])) for s in start)
        result = evaluate(env, policy, episodes=2, seed=30_000)
    assert drift < 1e-3
    assert policy.name == "hold" and result.to_json()["policy"] == "hold"
    assert [t.success for t in result.trials] == [False, False]
