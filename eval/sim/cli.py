"""`psr sim generate` and `psr sim eval`: demonstrations and closed-loop evaluation in the sim suite.

    psr sim generate --task T --episodes N --out DIR [--seed S] [--image-size P]
        Runs the force-aware expert on seeds S, S+1, ... (keeping successful demonstrations) and writes
        an RLDS dataset with its per-task norm stats through `psr_jax.data.rlds.write_dataset`
        (atomic: an interrupted run leaves nothing at DIR).
    psr sim eval --task T --policy scripted|blind|PATH --episodes N [--seed S] [--video DIR] [--out FILE]
                 [--max-steps N] [--action-noise SIGMA] [--image-size P]
        Success rate with a 95% Wilson interval; `--out` writes
        {"task", "policy", "success_rate", "wilson95": [lo, hi], "trials": [...]}. PATH is a trained PSR-VLA
        policy directory (`psr_train.policy.save_policy`, e.g. `psr demo`'s OUT/policy); it must have been
        trained for --task (a multi-task policy: one of its tasks), and is rendered at the camera resolution
        its training data had (policy.json "camera_image_size") unless --image-size says otherwise. `--action-noise SIGMA` adds an N(0, SIGMA^2) offset (radians) to every arm-joint
        target, redrawn every --replan-interval steps (`psr_eval.sim.action_noise`): with `scripted`, the
        task's error budget.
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

from psr_eval.sim.tasks import TASK_NAMES

from openpi_bridge.errors import ConfigError

DEFAULT_IMAGE_SIZE = 128  # camera pixels of psr sim generate / eval / snapshot unless told otherwise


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
        if trial.success or args.keep_failures:
            bar.update(1)
        bar.set_postfix(attempts=attempts, failed=stats["failed"])

    start = time.perf_counter()
    episodes = expert_episodes(
        args.task, episodes=args.episodes, seed=args.seed, image_size=args.image_size,
        keep_failures=args.keep_failures, on_episode=on_episode,
    )
    try:
        out = write_dataset(
            args.out, episodes, name=f"psr_sim_{args.task}", heldout_fraction=args.heldout_fraction,
            overwrite=args.overwrite,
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

    trained_for = trained.policy_tasks(trained.read_policy_manifest(path))
    if task not in trained_for:
        names = trained_for[0] if len(trained_for) == 1 else trained_for
        raise ConfigError(f"policy {path} was trained for task {names!r}, not for --task {task!r}")
    policy = trained.load_policy(path)
    policy.task = task  # a multi-task policy: this task's norm stats (each episode's reset sets it again)
    return policy


def policy_image_size(path: str) -> int | None:
    """The camera side a policy's training data had (policy.json "camera_image_size"), None if unknown."""
    from psr_train import policy as trained

    size = trained.read_policy_manifest(path).get("camera_image_size")
    if not size:
        return None
    if len(size) != 2 or size[0] != size[1]:
        raise ConfigError(f"policy {path} was trained on {size[0]}x{size[1]} images; the sim renders square "
                          f"ones: pass --image-size")
    return int(size[0])


def load_policy(spec: str, env: Any) -> Any:
    """`scripted` / `blind` -> the task's scripted policy; anything else is a policy directory."""
    from psr_eval.sim.experts import POLICY_KINDS, make_scripted_policy

    if spec in POLICY_KINDS:
        return make_scripted_policy(env.task.name, spec, env.kinematics)
    return load_checkpoint_policy(spec, env.task.name)


def _eval(args: argparse.Namespace) -> int:
    from psr_eval.sim.env import SimConfig, SimEnv
    from psr_eval.sim.evaluate import evaluate
    from psr_eval.sim.experts import POLICY_KINDS
    from tqdm import tqdm

    policy = None
    image_size = args.image_size
    if args.policy not in POLICY_KINDS:  # a policy directory: load (or fail) before building the scene
        policy = load_checkpoint_policy(args.policy, args.task)
        if image_size is None:  # the resolution the policy's training data was rendered at
            image_size = policy_image_size(args.policy)
    image_size = DEFAULT_IMAGE_SIZE if image_size is None else image_size
    # Scripted policies do not look at images: render only for videos and for learned policies.
    config = SimConfig(image_size=image_size, render=args.video is not None or policy is not None,
                       max_steps=args.max_steps)
    with SimEnv(args.task, config) as env:
        if policy is None:
            policy = load_policy(args.policy, env)
        name = args.policy
        if args.action_noise is not None:
            from psr_eval.sim.action_noise import ActionNoise, noisy_name

            policy = ActionNoise(policy, args.action_noise, period=args.replan_interval)
            name = noisy_name(args.policy, args.action_noise)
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
        f"(95% Wilson [{lo:.3f}, {hi:.3f}]; cameras {image_size} px)\n"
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
    gen.add_argument("--image-size", type=_positive, default=DEFAULT_IMAGE_SIZE, help="camera image side P (pixels)")
    gen.add_argument("--heldout-fraction", type=float, default=0.1, help="per-task held-out fraction")
    gen.add_argument("--keep-failures", action="store_true", help="also write failed attempts")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    gen.set_defaults(func=_generate)

    ev = sub.add_parser("eval", help="closed-loop success rate with a 95%% Wilson interval")
    ev.add_argument("--task", required=True, choices=TASK_NAMES)
    ev.add_argument("--policy", required=True, help="scripted | blind | PATH (a trained policy directory)")
    ev.add_argument("--episodes", required=True, type=_positive)
    ev.add_argument("--seed", type=int, default=0, help="first seed (episode i uses seed + i)")
    ev.add_argument("--replan-interval", type=_positive, default=1, help="actions executed per chunk")
    ev.add_argument("--image-size", type=_positive, default=None,
                    help=f"camera image side P (default: a policy's training resolution, else {DEFAULT_IMAGE_SIZE})")
    ev.add_argument("--video", default=None, help="directory for one video per episode")
    ev.add_argument("--out", default=None, help="JSON file for the result")
    ev.add_argument("--max-steps", type=_positive, default=None, help="episode step limit (default: the task's)")
    ev.add_argument("--action-noise", type=_nonnegative_float, default=None, metavar="SIGMA",
                    help="add N(0, SIGMA^2) radians to every arm-joint target, one draw per --replan-interval steps")
    ev.set_defaults(func=_eval)

    snap = sub.add_parser("snapshot", help="one PNG per camera of a task mid-episode (expert acting)")
    snap.add_argument("--task", required=True, choices=TASK_NAMES)
    snap.add_argument("--out", required=True, help="directory for <task>_<camera>.png")
    snap.add_argument("--seed", type=int, default=0)
    snap.add_argument("--step", type=int, default=45, help="expert control steps before the snapshot")
    snap.add_argument("--image-size", type=_positive, default=DEFAULT_IMAGE_SIZE)
    snap.set_defaults(func=_snapshot)
