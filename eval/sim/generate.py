"""Demonstrations from the force-aware scripted expert, as RLDS episode dicts for the dataset writer.

One episode (T control steps; the layout `psr_jax.data.episode` validates):
    steps/observation/{base_0_rgb, left_wrist_0_rgb, right_wrist_0_rgb}   uint8[T, P, P, 3]
    steps/observation/{ft, joint_state, joint_effort}                     float32[T, 12], [T, J], [T, J]
    steps/action                      float32[T, J]   the joint-position targets sent at step t
    steps/reward                      float32[T]      1.0 on the step that succeeded, else 0
    steps/is_first, is_last           bool[T]
    steps/is_terminal                 bool[T]         True on the last step iff the episode ended in a
                                                      terminal state (success/failure), not a timeout
    steps/language_instruction        str
    episode_metadata/{task, seed, success}
Step t pairs the observation seen before acting with the action taken; the observation after the last
action is not stored (RLDS convention).

What the dataset manifest records beside the episodes (`dataset_fields`, passed to `write_dataset`):
    delta_action_mask     bool[J]: joint-space data is learned as openpi's delta actions, arm joints
                          relative to the state the chunk starts from, grippers absolute; all False for
                          tool-tip data (`action_space` "tcp_delta", whose actions are deltas already)
    action_space          "joint" | "tcp_delta"
    input_channel_masks   {task: {ft, joint_state, joint_effort: bool[C]}}: the task's channel config,
                          the channels of an arm the task does not use (`Task.active_sides`) masked as
                          inputs, since they only fingerprint an episode; the data keeps them

Seeds: the i-th attempt uses seed + i. By default only successful demonstrations are kept (a failed
attempt is skipped and the next seed tried), so the kept seeds may have gaps.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import Recording, Trial, rollout
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.robot import ARM_DOF, CAMERAS, SIDES
from psr_eval.sim.tasks import get_task

FT_PER_SIDE = 6  # force + torque of one wrist sensor, in SIDES order (env.py)


def arm_joint_mask() -> np.ndarray:
    """bool[J]: True on the arm joints, False on the grippers (joint order of `robot.joint_names`)."""
    return np.array(([True] * ARM_DOF + [False]) * len(SIDES))


def input_channel_masks(task: str) -> dict[str, list[bool]]:
    """The task's channel config: {ft, joint_state, joint_effort: bool[C]}, False on the idle arms."""
    active = get_task(task).active_sides
    per_side = {"ft": FT_PER_SIDE, "joint_state": ARM_DOF + 1, "joint_effort": ARM_DOF + 1}
    return {field: [side in active for side in SIDES for _ in range(n)] for field, n in per_side.items()}


def dataset_fields(task: str, action_space: str = "joint") -> dict[str, Any]:
    """The manifest fields of a generated dataset (module docstring), as `write_dataset` keywords."""
    mask = arm_joint_mask() if action_space == "joint" else np.zeros(len(arm_joint_mask()), bool)
    return {"delta_action_mask": mask.tolist(), "action_space": action_space,
            "input_channel_masks": {task: input_channel_masks(task)}}


def episode_dict(env: SimEnv, trial: Trial, rec: Recording) -> dict[str, Any]:
    """The RLDS episode dict of one recorded rollout (see the module docstring)."""
    n = len(rec.actions)
    obs = {key: np.stack([o[key] for o in rec.observations]) for key in (*CAMERAS, "ft", "joint_state", "joint_effort")}
    flags = np.zeros(n, dtype=bool)
    first, last = flags.copy(), flags.copy()
    first[0], last[-1] = True, True
    terminal = flags.copy()
    terminal[-1] = rec.terminated
    return {
        "steps": {
            "observation": obs,
            "action": np.stack(rec.actions).astype(np.float32),
            "reward": np.asarray(rec.rewards, dtype=np.float32),
            "is_first": first,
            "is_last": last,
            "is_terminal": terminal,
            "language_instruction": env.episode.instruction,
        },
        "episode_metadata": {"task": env.task.name, "seed": trial.seed, "success": trial.success},
    }


def expert_episodes(
    task: str,
    *,
    episodes: int,
    seed: int = 0,
    image_size: int = 128,
    keep_failures: bool = False,
    max_attempts: int | None = None,
    on_episode: Callable[[Trial, int], None] | None = None,
) -> Iterator[dict[str, Any]]:
    """Yield `episodes` expert demonstrations of `task` (generated lazily, one at a time).

    `on_episode(trial, attempts_so_far)` is called after every attempt (a progress bar hook). Raises
    RuntimeError if `max_attempts` (default 2 * episodes + 10) attempts yield too few successes.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    limit = max_attempts if max_attempts is not None else 2 * episodes + 10
    env = SimEnv(task, SimConfig(image_size=image_size, render=True))
    try:
        policy = make_scripted_policy(env.task.name, "scripted", env.kinematics)
        kept, attempt = 0, 0
        while kept < episodes:
            if attempt >= limit:
                raise RuntimeError(
                    f"{task}: only {kept} of {episodes} demonstrations succeeded in {attempt} attempts "
                    f"(seeds {seed}..{seed + attempt - 1}); pass keep_failures=True to keep failed ones"
                )
            trial, rec = rollout(env, policy, seed + attempt, record=True)
            attempt += 1
            if on_episode is not None:
                on_episode(trial, attempt)
            if trial.success or keep_failures:
                kept += 1
                yield episode_dict(env, trial, rec)
    finally:
        env.close()
