"""The `tcp_delta` action space (`psr_eval.sim.cartesian`, `SimConfig.action_space`) and DART data
(`psr sim generate --inject-noise`). Seeds are 20000+ (never the closed-loop evaluation's 10000+i)."""

from __future__ import annotations

import json
import re
import types

import numpy as np
import pytest
from psr_eval.programs import cli
from psr_eval.sim.action_noise import ActionNoise
from psr_eval.sim.cartesian import TCP_DELTA_CHANNELS, check_action_space
from psr_eval.sim.env import EpisodeInfo, SimConfig, SimEnv
from psr_eval.sim.evaluate import rollout
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.generate import expert_episodes
from psr_eval.sim.robot import SIDES

from openpi_bridge.errors import ConfigError

ARM = {"left": slice(0, 6), "right": slice(7, 13)}


def _tcp(env: SimEnv, side: str, q: np.ndarray) -> np.ndarray:
    return env.kinematics.fk(side, np.asarray(q, np.float64)[ARM[side]])[0]


def test_layout_and_names():
    assert TCP_DELTA_CHANNELS == (0, 1, 2, 7, 8, 9)  # dx, dy, dz of each arm; 3..5 and 10..12 are padding
    assert check_action_space("tcp_delta") == "tcp_delta"
    with pytest.raises(ConfigError, match=re.escape("SimConfig.action_space: expected one of joint|tcp_delta, got 'cartesian'")):
        SimConfig(action_space="cartesian")


def test_ik_reaches_a_commanded_tool_tip_delta_within_half_a_millimetre():
    """On the real robot model with its sensor noise: the policy commands goal - measured TCP every step (the
    delta that holds a fixed goal 10-14 mm away). The env's IK target is exact at once, and after 1 s the
    simulated arm (forward kinematics of the true joint state) sits within 0.5 mm of the goal, the tool
    orientation unchanged."""
    with SimEnv("plug_insertion", SimConfig(render=False, action_space="tcp_delta")) as env:
        obs = env.reset(20000)
        q_true0 = env.data.qpos[env._qadr].copy()
        rot0 = {s: env.kinematics.fk(s, q_true0[ARM[s]])[1] for s in SIDES}
        goal = {"left": _tcp(env, "left", obs["joint_state"]) + [-0.005, 0.004, -0.009],
                "right": _tcp(env, "right", obs["joint_state"]) + [0.010, -0.006, 0.008]}
        for step in range(30):
            action = np.zeros(14, np.float32)
            for side in SIDES:  # channels 0..2 of each arm: goal minus the TCP measured in this observation
                action[ARM[side].start:ARM[side].start + 3] = goal[side] - _tcp(env, side, obs["joint_state"])
            obs = env.step(action).observation
            if step == 0:  # the joint targets the IK chose put the TCP on the goal (float32 action rounding)
                for side in SIDES:
                    assert np.linalg.norm(_tcp(env, side, env.data.ctrl) - goal[side]) < 1e-5
        q = env.data.qpos[env._qadr]
        for side in SIDES:
            assert np.linalg.norm(_tcp(env, side, q) - goal[side]) < 5e-4
            rot = env.kinematics.fk(side, q[ARM[side]])[1]
            assert np.linalg.norm(rot - rot0[side]) < 5e-3  # position-only: the reset orientation is held


@pytest.mark.parametrize("task", ["plug_insertion", "press_fit_assembly"])
def test_expert_succeeds_in_tcp_delta_space_on_the_joint_space_path(task):
    """The expert in tcp_delta succeeds where it does in joint space, and its tool tip follows the same path
    (it commands the same TCP targets; only the IK's warm start and held orientation differ)."""
    for seed in (20000, 20001):
        paths, results = {}, {}
        for space in ("joint", "tcp_delta"):
            with SimEnv(task, SimConfig(render=False, action_space=space)) as env:
                policy = make_scripted_policy(task, "scripted", env.kinematics, space)
                assert policy.action_space == space
                tips: list[np.ndarray] = []
                trial, rec = rollout(env, policy, seed, record=True,
                                     on_step=lambda e, tips=tips: tips.append(_tcp(e, "right", e.data.qpos[e._qadr])))
                paths[space], results[space] = np.array(tips), (trial.success, trial.steps)
                if space == "tcp_delta":  # padding channels are 0; deltas are mm, not joint angles
                    acts = np.stack(rec.actions)
                    assert np.all(acts[:, [3, 4, 5, 10, 11, 12]] == 0) and np.abs(acts[:, list(TCP_DELTA_CHANNELS)]).max() < 0.05
        assert results["joint"][0] and results["tcp_delta"] == results["joint"], (seed, results)
        assert np.abs(paths["joint"] - paths["tcp_delta"]).max() < 5e-4


class ZeroDelta:
    """A tcp_delta policy: hold still (for the wrapper and CLI checks)."""

    name, action_space = "zero", "tcp_delta"

    def infer(self, observation):
        return {"actions": np.zeros((1, 14), np.float32)}


def test_action_noise_in_tcp_delta_is_metres_on_the_tool_tip_channels():
    noisy = ActionNoise(ZeroDelta(), 0.0005, period=10)
    assert noisy.name == "zero+noise0.5mm" and noisy.action_space == "tcp_delta"
    noisy.reset(EpisodeInfo("plug_insertion", 20003, "insert", None))
    rows = np.stack([noisy.infer({})["actions"][0] for _ in range(11)])
    want = np.random.default_rng([20003, 7, 0]).normal(0.0, 0.0005, 6)
    np.testing.assert_allclose(rows[0, list(TCP_DELTA_CHANNELS)], want.astype(np.float32), rtol=1e-6)
    others = [c for c in range(14) if c not in TCP_DELTA_CHANNELS]
    assert np.all(rows[:, others] == 0) and np.array_equal(rows[0], rows[9]) and not np.array_equal(rows[9], rows[10])
    assert len(noisy.clean_actions) == 11 and all(np.all(c == 0) for c in noisy.clean_actions)


def test_cli_eval_action_space(tmp_path, capsys, monkeypatch):
    """The scripted expert runs in tcp_delta (noise in metres, named so); a policy of one space in an env of
    the other is one line, exit 2 (the loader is replaced by one that returns a tcp_delta policy)."""
    out = tmp_path / "r.json"
    args = ["sim", "eval", "--task", "plug_insertion", "--policy", "scripted", "--episodes", "1", "--seed", "20000"]
    assert cli.main([*args, "--action-space", "tcp_delta", "--action-noise", "0.0005", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["policy"] == "scripted+noise0.5mm" and res["success_rate"] == 1.0
    capsys.readouterr()
    monkeypatch.setattr("psr_eval.sim.cli.load_checkpoint_policy", lambda path, task: ZeroDelta())
    args = ["sim", "eval", "--task", "plug_insertion", "--policy", str(tmp_path), "--episodes", "1"]
    assert cli.main([*args, "--action-space", "joint"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "acts in the 'tcp_delta' action space, but the env runs 'joint'" in err


def _replay(task: str, seed: int, actions: np.ndarray, space: str) -> np.ndarray:
    """joint_state observations of `seed` stepped with `actions` (the env is deterministic given both)."""
    with SimEnv(task, SimConfig(render=False, action_space=space)) as env:
        states = [env.reset(seed)["joint_state"]]
        for a in actions[:-1]:
            states.append(env.step(a).observation["joint_state"])
    return np.stack(states)


@pytest.mark.parametrize(("space", "sigma"), [("joint", 0.01), ("tcp_delta", 0.004)])
def test_dart_records_the_clean_expert_labels(space, sigma):
    """With --inject-noise the recorded states are those of the noisy execution (replaying label + offset
    reproduces them exactly; replaying the labels alone does not), the trajectory differs from the noiseless
    one, and sigma = 0 writes exactly the noiseless data."""
    task, seed = "plug_insertion", 20000

    def one(noise):
        return next(expert_episodes(task, episodes=1, seed=seed, image_size=16, action_space=space, inject_noise=noise))

    clean, noisy, zero = one(None), one(sigma), one(0.0)
    labels, states = noisy["steps"]["action"], noisy["steps"]["observation"]["joint_state"]
    offsets = ActionNoise(types.SimpleNamespace(action_space=space), sigma, period=10)  # the generator's draws
    offsets.reset(EpisodeInfo(task, seed, "", None))
    executed = (labels.astype(np.float64) + np.stack([offsets.offset(t) for t in range(len(labels))])).astype(np.float32)
    np.testing.assert_array_equal(_replay(task, seed, executed, space), states)
    n = min(len(states), len(clean["steps"]["action"]))
    assert np.abs(_replay(task, seed, labels, space)[:n] - states[:n]).max() > 1e-3
    assert np.abs(clean["steps"]["observation"]["joint_state"][:n] - states[:n]).max() > 1e-3
    for key in ("action", "reward", "is_terminal"):
        np.testing.assert_array_equal(zero["steps"][key], clean["steps"][key])
    for key, value in clean["steps"]["observation"].items():
        np.testing.assert_array_equal(zero["steps"]["observation"][key], value)
    assert zero["episode_metadata"] == clean["episode_metadata"]


def test_cli_generate_records_the_action_space(tmp_path):
    out = tmp_path / "ds"
    assert cli.main(["sim", "generate", "--task", "plug_insertion", "--episodes", "2", "--seed", "20000", "--out",
                     str(out), "--image-size", "16", "--action-space", "tcp_delta", "--inject-noise", "0.002",
                     "--heldout-fraction", "0"]) == 0
    manifest = json.loads((out / "psr_dataset.json").read_text())
    assert manifest["action_space"] == "tcp_delta" and manifest["delta_action_mask"] == [False] * 14
    assert [e["seed"] for e in manifest["episodes"]] == [20000, 20001]


def test_copy_state_from_continues_the_episode_exactly():
    """A copy taken mid-episode, stepped with the same actions as the original, reads the same observations
    (physics, sensor-noise streams and the tcp_delta reference copied), and the original is untouched."""
    cfg = SimConfig(render=False, action_space="tcp_delta")
    with SimEnv("plug_insertion", cfg) as env, SimEnv("plug_insertion", cfg) as twin:
        policy = make_scripted_policy("plug_insertion", "scripted", env.kinematics, "tcp_delta")
        obs = env.reset(20002)
        policy.reset(env.episode)
        for _ in range(40):
            obs = env.step(policy.infer(obs)["actions"][0]).observation
        before = (env.data.qpos.copy(), env.data.qvel.copy(), env.steps)
        twin.copy_state_from(env)
        assert np.array_equal(env.data.qpos, before[0]) and np.array_equal(env.data.qvel, before[1])
        assert env.steps == twin.steps == before[2] == 40
        actions = [policy.infer(obs)["actions"][0]] + [np.full(14, 1e-3, np.float32)] * 5
        got = [twin.step(a) for a in actions]
        want = [env.step(a) for a in actions]
        for g, w in zip(got, want, strict=True):
            assert g.info == w.info
            for key in ("ft", "joint_state", "joint_effort"):
                np.testing.assert_array_equal(g.observation[key], w.observation[key])
        with pytest.raises(ValueError, match="another task or config"):
            SimEnv("plug_insertion", SimConfig(render=False)).copy_state_from(env)
