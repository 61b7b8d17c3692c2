"""Camera snapshots of a task mid-episode (the expert acting), e.g. for the docs' PNGs.

    psr sim snapshot --task plug_insertion --out docs --step 45
writes docs/plug_insertion_{base_0_rgb, left_wrist_0_rgb, right_wrist_0_rgb}.png, exactly the uint8
images a policy observes at that step (P x P, no resampling).
"""

from __future__ import annotations

import pathlib

import numpy as np
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.robot import CAMERAS


def snapshot(task: str, *, seed: int = 0, step: int = 45, image_size: int = 128, task_version: int = 2) -> dict[str, np.ndarray]:
    """camera -> uint8[P, P, 3] after `step` expert control steps of episode `seed` (or at its end), in the
    task design `task_version`."""
    with SimEnv(task, SimConfig(image_size=image_size, task_version=task_version)) as env:
        policy = make_scripted_policy(env.task.name, "scripted", env.kinematics)
        obs = env.reset(seed)
        policy.reset(env.episode)
        for _ in range(step):
            result = env.step(policy.infer(obs)["actions"][0])
            obs = result.observation
            if result.terminated or result.truncated:
                break
        return {cam: obs[cam] for cam in CAMERAS}


def write_snapshot(task: str, out_dir: str | pathlib.Path, **kwargs) -> list[pathlib.Path]:
    """Write one PNG per camera as `<out_dir>/<task>_<camera>.png`; returns the paths."""
    import matplotlib.image

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for cam, image in snapshot(task, **kwargs).items():
        path = out / f"{task}_{cam}.png"
        matplotlib.image.imsave(path, image)
        paths.append(path)
    return paths
