"""Tasks v3 (`SimConfig.task_version=3`, docs/sim_tasks.md): touch decides, the cameras only find the target.

The hidden parameters reach no channel but touch (not the prompt, not the rendering), the start is beyond the
lead-ins' capture, and on a few design seeds the expert succeeds where `proprio` (no touch) and `blind` fail.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import rollout
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.robot import CAMERAS
from psr_eval.sim.tasks import TASK_NAMES, get_task

from openpi_bridge.errors import ConfigError


@pytest.fixture(scope="module")
def envs():
    envs = {t: SimEnv(t, SimConfig(render=False, task_version=3)) for t in TASK_NAMES}
    yield envs
    for env in envs.values():
        env.close()


def test_version_is_opt_in_and_checked():
    assert get_task("plug_insertion").version == 2
    assert get_task("plug_insertion", 3).version == 3
    with pytest.raises(ConfigError, match="task_version"):
        SimConfig(task_version=4)
    with pytest.raises(ConfigError, match="version 3"):
        SimEnv(get_task("plug_insertion", 3), SimConfig(render=False))
    # v2's draws are untouched by v3's extra parameters
    v2, v3 = get_task("press_fit_assembly").sample(20001), get_task("press_fit_assembly", 3).sample(20001)
    assert (v2.housing_xy, v2.housing_top) == (v3.housing_xy, v3.housing_top) and v2.fixture_force is None


@pytest.mark.parametrize("task", ["plug_insertion", "press_fit_assembly"])
def test_hidden_height_and_forces_are_not_rendered(task):
    """Two episodes that differ only in the hidden parameters (height, latch / press fit, clip / fixture) look
    the same to every camera: the cameras see a cover plate at a fixed height."""
    t = get_task(task, 3)
    p = t.sample(20000)
    if task == "plug_insertion":
        other = dataclasses.replace(p, socket_top=p.socket_top + 0.02, latch_force=9.0, clip_force=40.0)
    else:
        other = dataclasses.replace(p, housing_top=p.housing_top - 0.02, press_force=9.0, fixture_force=40.0)
    with SimEnv(task, SimConfig(image_size=48, task_version=3)) as env:
        a = env.reset(20000, params=p)
        b = env.reset(20000, params=other)
    for cam in CAMERAS:
        np.testing.assert_array_equal(a[cam], b[cam])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_start_is_beyond_the_capture_radius(task):
    t = get_task(task, 3)
    for seed in (20000, 20001, 20002):
        p = t.sample(seed)
        starts = t.initial_tcp(p, np.random.default_rng([seed, 1]))
        if task == "plug_insertion":
            targets = {"right": np.asarray(p.socket_xy)}
        elif task == "press_fit_assembly":
            targets = {"right": np.asarray(p.housing_xy)}
        else:
            marks = t.mark_world(p)[:, :2]
            targets = {"left": marks[0], "right": marks[1]}
        for side, xy in targets.items():
            assert 0.015 <= np.linalg.norm(starts[side][:2] - xy) <= 0.03


# Measured with `psr sim eval --task-version 3 --seed 20000 --episodes 40` (docs/sim_tasks.md): the first three
# design seeds of each task, per policy (on the 40 seeds: scripted 40, 40 and 39 of 40; proprio 15, 28 and
# 15; blind 5, 2 and 5, for plug_insertion / board_wiping / press_fit_assembly).
V3_OUTCOMES = {
    "plug_insertion": {"scripted": [True, True, True], "proprio": [False, False, False],
                       "blind": [False, False, False]},
    "board_wiping": {"scripted": [True, True, True], "proprio": [True, True, False], "blind": [False, False, False]},
    "press_fit_assembly": {"scripted": [True, True, True], "proprio": [False, False, False],
                           "blind": [False, False, False]},
}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_v3_scripted_proprio_blind_on_design_seeds(task, envs):
    env = envs[task]
    for kind, expected in V3_OUTCOMES[task].items():
        policy = make_scripted_policy(task, kind, env.kinematics, task_version=3)
        trials = [rollout(env, policy, seed)[0] for seed in (20000, 20001, 20002)]
        assert [t.success for t in trials] == expected, (kind, [t.failure for t in trials])
        assert all(t.failure is not None for t in trials if not t.success)
