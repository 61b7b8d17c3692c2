"""Demonstrations from the force-aware scripted expert, as RLDS episode dicts for the dataset writer.

One episode (T control steps; the layout `psr_jax.data.episode` validates):
    steps/observation/{base_0_rgb, left_wrist_0_rgb, right_wrist_0_rgb}   uint8[T, P, P, 3]
    steps/observation/{ft, joint_state, joint_effort}                     float32[T, 12], [T, J], [T, J]
    steps/action                      float32[T, J]   the expert's action at step t, in the dataset's action
                                                      space (`joint`: joint-position targets; `tcp_delta`:
                                                      tool-tip deltas, see `psr_eval.sim.cartesian`)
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

DART (`inject_noise=SIGMA`, `psr sim generate --inject-noise`; Laskey et al., 2017): the env executes the
expert's action plus an offset e ~ N(0, SIGMA^2) on the arm channels (radians in `joint`, metres in
`tcp_delta`; `psr_eval.sim.action_noise.ActionNoise`), while the dataset records the clean expert's action,
so the states cover the expert's recoveries from errors and the labels say how to recover. One draw holds
for `noise_period` steps (default 10), not a fresh one every step: a learned policy executes a chunk open
loop and errs by a mostly common offset per chunk (the error model of the error budget), and DART's noise
should look like the learner's errors; a fresh draw every step makes step-to-step jumps a chunked policy does
not make (issue 17 measured, at the same 5 mrad, 9/20 successes with per-step draws against 19/20 with one
draw per 10 steps: the jumps, not the offset, exceed the force limit). The draws are a function of the seed.
Under noise every attempt is kept, failed ones too (DART does: the labels are still the expert's, and the
states before a failure are the ones a learner most needs labelled); `episode_metadata/success` says how the
noisy execution ended. The noiseless expert is `inject_noise=None` (SIGMA = 0 gives the same data).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from psr_eval.sim.action_noise import ActionNoise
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


def episode_dict(env: SimEnv, trial: Trial, rec: Recording, labels: list[np.ndarray] | None = None) -> dict[str, Any]:
    """The RLDS episode dict of one recorded rollout (see the module docstring); `labels` (one per step)
    replace the executed actions as `steps/action` (DART)."""
    n = len(rec.actions)
    actions = rec.actions if labels is None else labels
    if len(actions) != n:
        raise ValueError(f"episode_dict: {len(actions)} labels for {n} steps")
    obs = {key: np.stack([o[key] for o in rec.observations]) for key in (*CAMERAS, "ft", "joint_state", "joint_effort")}
    flags = np.zeros(n, dtype=bool)
    first, last = flags.copy(), flags.copy()
    first[0], last[-1] = True, True
    terminal = flags.copy()
    terminal[-1] = rec.terminated
    return {
        "steps": {
            "observation": obs,
            "action": np.stack(actions).astype(np.float32),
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
    action_space: str = "joint",
    inject_noise: float | None = None,
    noise_period: int = 10,
    task_version: int = 2,
) -> Iterator[dict[str, Any]]:
    """Yield `episodes` expert demonstrations of `task` (generated lazily, one at a time) in `action_space`.

    `inject_noise` (radians or metres, see the module docstring) executes noisy actions and records the
    clean ones; it keeps failed attempts. `task_version` selects the task design (`SimConfig.task_version`). `on_episode(trial, attempts_so_far)` is called after every attempt
    (a progress bar hook). Raises RuntimeError if `max_attempts` (default 2 * episodes + 10) attempts yield
    too few successes.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    limit = max_attempts if max_attempts is not None else 2 * episodes + 10
    env = SimEnv(task, SimConfig(image_size=image_size, render=True, action_space=action_space, task_version=task_version))
    try:
        policy = expert = make_scripted_policy(env.task.name, "scripted", env.kinematics, action_space)
        if inject_noise is not None:
            policy = ActionNoise(expert, inject_noise, period=noise_period)
            keep_failures = True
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
                # The expert answers one-step chunks, so its clean chunks are the per-step labels.
                labels = None if inject_noise is None else [c[0] for c in policy.clean_actions]
                yield episode_dict(env, trial, rec, labels)
    finally:
        env.close()
