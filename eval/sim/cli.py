"""`psr sim generate` and `psr sim eval`: demonstrations and closed-loop evaluation in the sim suite.

    psr sim generate --task T --episodes N --out DIR [--seed S] [--image-size P] [--action-space joint|tcp_delta]
                     [--inject-noise SIGMA [--noise-period N]]
        Runs the force-aware expert on seeds S, S+1, ... (keeping successful demonstrations) and writes
        an RLDS dataset with its per-task norm stats through `psr_jax.data.rlds.write_dataset`
        (atomic: an interrupted run leaves nothing at DIR). The actions are in --action-space
        (`psr_eval.sim.cartesian`; recorded as the manifest's "action_space"). `--inject-noise SIGMA` is DART
        (`psr_eval.sim.generate`): noisy actions executed, the clean expert's recorded, failures kept.
    psr sim eval --task T --policy scripted|blind|PATH --episodes N [--seed S] [--video DIR] [--out FILE]
                 [--max-steps N] [--action-noise SIGMA] [--action-space joint|tcp_delta]
        Success rate with a 95% Wilson interval; `--out` writes
        {"task", "policy", "success_rate", "wilson95": [lo, hi], "trials": [...]}. PATH is a trained PSR-VLA
        policy directory (`psr_train.policy.save_policy`, e.g. `psr demo`'s OUT/policy); it must have been
        trained for --task. The env runs in --action-space (default: the policy's; `joint` for the scripted
        policies, which run in either); a policy of another space is refused. `--action-noise SIGMA` adds an
        N(0, SIGMA^2) offset (radians in joint, metres in tcp_delta) to every arm channel, redrawn every
        --replan-interval steps (`psr_eval.sim.action_noise`): with `scripted`, the task's error budget.
    psr sim snapshot --task T --out DIR [--seed S] [--step N] [--image-size P]
        One PNG per camera after N expert steps (the docs' pictures).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

from psr_eval.sim.cartesian import ACTION_SPACES, require_same_space
from psr_eval.sim.robot import NUM_JOINTS
from psr_eval.sim.tasks import TASK_NAMES

from openpi_bridge.errors import ConfigError


def _generate(args: argparse.Namespace) -> int:
    from psr_eval.sim.generate import expert_episodes
    from tqdm import tqdm

    from psr_jax.data.rlds import write_dataset

    if pathlib.Path(args.out).exists() and not args.overwrite:  # fail before minutes of simulation, not after
        raise FileExistsError(f"{args.out} exists; pass --overwrite to replace it")
    bar = tqdm(total=args.episodes, desc=f"generate {args.task}", unit="ep", file=sys.stderr)
    stats = {"attempts": 0, "failed": 0}

    def on_episode(trial, attempts):
        stats["attempts"] = attempts
        stats["failed"] += not trial.success
        if trial.success or keep_failures:
            bar.update(1)
        bar.set_postfix(attempts=attempts, failed=stats["failed"])

    start = time.perf_counter()
    keep_failures = args.keep_failures or args.inject_noise is not None  # DART keeps them (see generate.py)
    episodes = expert_episodes(
        args.task, episodes=args.episodes, seed=args.seed, image_size=args.image_size,
        keep_failures=keep_failures, on_episode=on_episode, action_space=args.action_space,
        inject_noise=args.inject_noise, noise_period=args.noise_period,
    )
    # tcp_delta actions are deltas already: no channel is made relative to the state by the pipeline.
    mask = [False] * NUM_JOINTS if args.action_space == "tcp_delta" else None
    try:
        out = write_dataset(
            args.out, episodes, name=f"psr_sim_{args.task}", heldout_fraction=args.heldout_fraction,
            overwrite=args.overwrite, action_space=args.action_space, delta_action_mask=mask,
        )
    finally:
        bar.close()
    elapsed = time.perf_counter() - start
    sys.stdout.write(
        f"wrote {args.episodes} {args.task} episodes ({stats['attempts']} attempts, {stats['failed']} failed) "
        f"to {out} in {elapsed:.1f} s ({elapsed / max(stats['attempts'], 1):.2f} s per attempt)\n"
    )
    return 0


def load_checkpoint_policy(path: str, task: str) -> Any:
    """A trained PSR-VLA policy directory -> its `PSRPolicy`, checked to be trained for `task`.

    FileNotFoundError names a missing directory / policy.json / part, ConfigError a policy of another task,
    PolicyFormatError an unreadable directory; the policy.json is read (and the task compared) before any array."""
    from psr_train import policy as trained

    trained_for = trained.read_policy_manifest(path)["task"]
    if trained_for != task:
        raise ConfigError(f"policy {path} was trained for task {trained_for!r}, not for --task {task!r}")
    return trained.load_policy(path)


def load_policy(spec: str, env: Any) -> Any:
    """`scripted` / `blind` -> the task's scripted policy (in the env's action space); anything else is a
    policy directory, which must act in the env's action space (ConfigError otherwise)."""
    from psr_eval.sim.experts import POLICY_KINDS, make_scripted_policy

    if spec in POLICY_KINDS:
        return make_scripted_policy(env.task.name, spec, env.kinematics, env.action_space)
    policy = load_checkpoint_policy(spec, env.task.name)
    require_same_space(policy, env.action_space, spec)
    return policy


def _eval(args: argparse.Namespace) -> int:
    from psr_eval.sim.env import SimConfig, SimEnv
    from psr_eval.sim.evaluate import evaluate
    from psr_eval.sim.experts import POLICY_KINDS
    from tqdm import tqdm

    policy, space = None, args.action_space or "joint"
    if args.policy not in POLICY_KINDS:  # a policy directory: load (or fail) before building the scene
        policy = load_checkpoint_policy(args.policy, args.task)
        space = args.action_space or getattr(policy, "action_space", "joint")
        require_same_space(policy, space, args.policy)
    # Scripted policies do not look at images: render only for videos and for learned policies.
    config = SimConfig(image_size=args.image_size, render=args.video is not None or policy is not None,
                       max_steps=args.max_steps, action_space=space)
    with SimEnv(args.task, config) as env:
        if policy is None:
            policy = load_policy(args.policy, env)
        name = args.policy
        if args.action_noise is not None:
            from psr_eval.sim.action_noise import ActionNoise, noisy_name

            policy = ActionNoise(policy, args.action_noise, period=args.replan_interval)
            name = noisy_name(args.policy, args.action_noise, space)
        bar = tqdm(total=args.episodes, desc=f"eval {args.task} [{args.policy}]", unit="ep", file=sys.stderr)
        wins = [0]

        def progress(trial):
            wins[0] += trial.success
            bar.update(1)
            bar.set_postfix(success=f"{wins[0]}/{bar.n}")

        try:
            result = evaluate(
                env, policy, episodes=args.episodes, seed=args.seed, replan_interval=args.replan_interval,
                policy_name=name, video_dir=args.video, progress=progress,
            )
        finally:
            bar.close()
    lo, hi = result.wilson95
    sys.stdout.write(
        f"{result.task} [{result.policy}]: {result.successes}/{len(result.trials)} = {result.success_rate:.3f} "
        f"(95% Wilson [{lo:.3f}, {hi:.3f}])\n"
    )
    if args.out is not None:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result.to_json(), indent=2) + "\n")
    return 0


def _snapshot(args: argparse.Namespace) -> int:
    from psr_eval.sim.snapshot import write_snapshot

    for path in write_snapshot(args.task, args.out, seed=args.seed, step=args.step, image_size=args.image_size):
        sys.stdout.write(f"{path}\n")
    return 0


def _positive(value: str) -> int:
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return n


def _nonnegative_float(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}") from None
    if not (x >= 0 and x < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {value!r}")
    return x


def register(subparsers: Any) -> None:
    sim = subparsers.add_parser("sim", help="simulation suite: generate demonstrations, evaluate policies")
    sub = sim.add_subparsers(dest="sim_command", required=True)

    gen = sub.add_parser("generate", help="expert demonstrations -> RLDS dataset + norm stats")
    gen.add_argument("--task", required=True, choices=TASK_NAMES)
    gen.add_argument("--episodes", required=True, type=_positive, help="successful demonstrations to write")
    gen.add_argument("--out", required=True, help="dataset directory to create")
    gen.add_argument("--seed", type=int, default=0, help="first seed (attempt i uses seed + i)")
    gen.add_argument("--image-size", type=_positive, default=128, help="camera image side P (pixels)")
    gen.add_argument("--heldout-fraction", type=float, default=0.1, help="per-task held-out fraction")
    gen.add_argument("--keep-failures", action="store_true", help="also write failed attempts")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    gen.add_argument("--action-space", choices=ACTION_SPACES, default="joint",
                     help="joint: absolute joint-position targets (rad); tcp_delta: tool-tip position deltas (m) "
                          "solved by IK in the env (default joint)")
    gen.add_argument("--inject-noise", type=_nonnegative_float, default=None, metavar="SIGMA",
                     help="DART: execute the expert's action + N(0, SIGMA^2) on the arm channels (radians for joint, "
                          "metres for tcp_delta), one draw per --noise-period steps, and record the clean action; "
                          "failed attempts are kept")
    gen.add_argument("--noise-period", type=_positive, default=10,
                     help="control steps per --inject-noise draw (default 10, a chunk executed open loop)")
    gen.set_defaults(func=_generate)

    ev = sub.add_parser("eval", help="closed-loop success rate with a 95%% Wilson interval")
    ev.add_argument("--task", required=True, choices=TASK_NAMES)
    ev.add_argument("--policy", required=True, help="scripted | blind | PATH (a trained policy directory)")
    ev.add_argument("--episodes", required=True, type=_positive)
    ev.add_argument("--seed", type=int, default=0, help="first seed (episode i uses seed + i)")
    ev.add_argument("--replan-interval", type=_positive, default=1, help="actions executed per chunk")
    ev.add_argument("--image-size", type=_positive, default=128)
    ev.add_argument("--video", default=None, help="directory for one video per episode")
    ev.add_argument("--out", default=None, help="JSON file for the result")
    ev.add_argument("--max-steps", type=_positive, default=None, help="episode step limit (default: the task's)")
    ev.add_argument("--action-noise", type=_nonnegative_float, default=None, metavar="SIGMA",
                    help="add N(0, SIGMA^2) to every arm channel (radians for joint, metres for tcp_delta), "
                         "one draw per --replan-interval steps")
    ev.add_argument("--action-space", choices=ACTION_SPACES, default=None,
                    help="the env's action space (default: the policy's; joint for scripted|blind, which run in "
                         "either); a policy of another space is refused")
    ev.set_defaults(func=_eval)

    snap = sub.add_parser("snapshot", help="one PNG per camera of a task mid-episode (expert acting)")
    snap.add_argument("--task", required=True, choices=TASK_NAMES)
    snap.add_argument("--out", required=True, help="directory for <task>_<camera>.png")
    snap.add_argument("--seed", type=int, default=0)
    snap.add_argument("--step", type=int, default=45, help="expert control steps before the snapshot")
    snap.add_argument("--image-size", type=_positive, default=128)
    snap.set_defaults(func=_snapshot)
