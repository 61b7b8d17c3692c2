"""`proprio`, the reference without touch: it never reads F/T or efforts, and what it scores on design seeds."""

from __future__ import annotations

import numpy as np
import pytest
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import rollout
from psr_eval.sim.experts import POLICY_KINDS, make_scripted_policy
from psr_eval.sim.tasks import TASK_NAMES

TOUCH_KEYS = ("ft", "joint_effort")


@pytest.fixture(scope="module")
def envs():
    envs = {t: SimEnv(t, SimConfig(render=False)) for t in TASK_NAMES}
    yield envs
    for env in envs.values():
        env.close()


def _actions(env: SimEnv, kind: str, seed: int, garbage: np.random.Generator | None, steps: int = 120) -> np.ndarray:
    """The policy's actions over `steps` control steps of episode `seed`; `garbage` replaces every F/T and
    effort reading the policy is given by huge random (finite) values."""
    policy = make_scripted_policy(env.task.name, kind, env.kinematics)
    obs = env.reset(seed)
    policy.reset(env.episode)
    out = []
    for _ in range(steps):
        given = dict(obs)
        if garbage is not None:
            for key in TOUCH_KEYS:
                given[key] = garbage.uniform(-1e6, 1e6, obs[key].shape).astype(np.float32)
        action = policy.infer(given)["actions"][0]
        out.append(action)
        step = env.step(action)
        obs = step.observation
        if step.terminated or step.truncated:
            break
    return np.stack(out)


def test_proprio_is_a_policy_kind():
    assert "proprio" in POLICY_KINDS
    assert POLICY_KINDS == ("scripted", "blind", "proprio", "hold")


@pytest.mark.parametrize("task", TASK_NAMES)
def test_proprio_never_reads_ft_or_efforts(task, envs):
    """Garbage in the F/T and effort streams gives identical actions over an episode (into contact: 120
    steps reach it on every task); the expert, given the same garbage, acts differently (the test can fail)."""
    env = envs[task]
    clean = _actions(env, "proprio", 20000, None)
    noisy = _actions(env, "proprio", 20000, np.random.default_rng(0))
    np.testing.assert_array_equal(clean, noisy)
    assert len(clean) >= 60
    expert_clean = _actions(env, "scripted", 20000, None, steps=60)
    expert_noisy = _actions(env, "scripted", 20000, np.random.default_rng(0), steps=60)
    n = min(len(expert_clean), len(expert_noisy))
    assert not np.array_equal(expert_clean[:n], expert_noisy[:n])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_proprio_on_design_seeds(task, envs):
    """On the current tasks (v2) a constant offset below the measured tip solves every task: seeds
    20000-20003 all succeed (the sweep's 40-episode rates are in docs/sim_tasks.md)."""
    env = envs[task]
    policy = make_scripted_policy(task, "proprio", env.kinematics)
    trials = [rollout(env, policy, seed)[0] for seed in range(20000, 20004)]
    assert [t.success for t in trials] == [True] * 4, [t.failure for t in trials]


def test_proprio_runs_in_tcp_delta(envs):
    """The same plan in the tool-tip delta action space: its deltas are the offsets it commands."""
    with SimEnv("plug_insertion", SimConfig(render=False, action_space="tcp_delta")) as env:
        policy = make_scripted_policy("plug_insertion", "proprio", env.kinematics, "tcp_delta")
        trial, _ = rollout(env, policy, 20000)
    assert trial.success
