"""`psr sim generate` and `psr sim eval`: demonstrations and closed-loop evaluation in the sim suite.

    psr sim generate --task T --episodes N --out DIR [--seed S] [--image-size P] [--action-space joint|tcp_delta]
                     [--inject-noise SIGMA [--noise-period N]]
        Runs the force-aware expert on seeds S, S+1, ... (keeping successful demonstrations) and writes
        an RLDS dataset with its per-task norm stats through `psr_jax.data.rlds.write_dataset`
        (atomic: an interrupted run leaves nothing at DIR). The actions are in --action-space
        (`psr_eval.sim.cartesian`; recorded as the manifest's "action_space"). `--inject-noise SIGMA` is DART
        (`psr_eval.sim.generate`): noisy actions executed, the clean expert's recorded, failures kept.
    psr sim eval --task T --policy scripted|blind|proprio|hold|PATH --episodes N [--seed S] [--video DIR] [--out FILE]
                 [--max-steps N] [--action-noise SIGMA] [--action-space joint|tcp_delta] [--image-size P]
                 [--replan-interval R[,R2,...]] [--ensemble-decay M] [--knockout ft|effort|images[,...]]
        Success rate with a 95% Wilson interval; `--out` writes
        {"task", "policy", "knockout", "success_rate", "wilson95": [lo, hi], "trials": [...], "task_version"}. PATH is a trained PSR-VLA
        policy directory (`psr_train.policy.save_policy`, e.g. `psr demo`'s OUT/policy); it must have been
        trained for --task (a multi-task policy: one of its tasks), and is rendered at the camera resolution
        its training data had (policy.json "camera_image_size") unless --image-size says otherwise.
        The env runs in --action-space (default: the policy's; `joint` for the scripted
        policies, which run in either); a policy of another space is refused. `--action-noise SIGMA` adds an
        N(0, SIGMA^2) offset (radians in joint, metres in tcp_delta) to every arm channel, redrawn every
        --replan-interval steps (`psr_eval.sim.action_noise`): with `scripted`, the task's error budget.
        `--ensemble-decay M` executes the temporal ensemble of the overlapping chunks
        (ACT's weights exp(-M i), i = 0 the oldest; `psr_train.temporal_ensemble`). A comma list of replan
        intervals evaluates each on the same seeds (success against R; each as its own run would: a fresh
        fork of the policy per R; videos under DIR/R<R>/); `--out` then writes {"task", "policy", "replan_intervals": [R, ...],
        "results": [{"replan_interval": R, <the single-run keys>}, ...], "task_version"}.
        `--knockout` (a learned policy only; `psr_train.knockout`): the named inputs reach the policy stuck at
        their values at the episode's first step; the result's "knockout" lists them ([] without the flag).
    psr sim snapshot --task T --out DIR [--seed S] [--step N] [--image-size P]
        One PNG per camera after N expert steps (the docs' pictures).
    Every command takes --task-version 2|3 (default 2): the task design (`SimConfig.task_version`, docs/sim_tasks.md);
    generate records it in the dataset manifest ("task_version"), eval in its result JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

from psr_eval.sim.cartesian import ACTION_SPACES, require_same_space
from psr_eval.sim.tasks import TASK_NAMES, TASK_VERSIONS

from openpi_bridge.errors import ConfigError
from psr_jax.cli_types import nonnegative_float, positive_int

DEFAULT_IMAGE_SIZE = 128  # camera pixels of psr sim generate / eval / snapshot unless told otherwise


def _generate(args: argparse.Namespace) -> int:
    from psr_eval.sim.generate import dataset_fields, expert_episodes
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
        inject_noise=args.inject_noise, noise_period=args.noise_period, task_version=args.task_version,
    )
    try:
        out = write_dataset(
            args.out, episodes, name=f"psr_sim_{args.task}", heldout_fraction=args.heldout_fraction,
            overwrite=args.overwrite, **dataset_fields(args.task, args.action_space),
            manifest_extra=lambda: {"task_version": args.task_version},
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
    """`scripted` / `blind` / `proprio` / `hold` -> the task's scripted policy (in the env's action space); anything else is a
    policy directory, which must act in the env's action space (ConfigError otherwise)."""
    from psr_eval.sim.experts import POLICY_KINDS, make_scripted_policy

    if spec in POLICY_KINDS:
        return make_scripted_policy(env.task.name, spec, env.kinematics, env.action_space, env.task.version)
    policy = load_checkpoint_policy(spec, env.task.name)
    require_same_space(policy, env.action_space, spec)
    return policy


def _eval(args: argparse.Namespace) -> int:
    from psr_eval.sim.env import SimConfig, SimEnv
    from psr_eval.sim.evaluate import evaluate
    from psr_eval.sim.experts import POLICY_KINDS
    from psr_train.knockout import parse_knockout
    from tqdm import tqdm

    knockout = parse_knockout(args.knockout)  # a wrong name: one line, before anything loads
    if knockout and args.policy in POLICY_KINDS:
        raise ConfigError(f"--knockout replaces a learned policy's inputs; --policy {args.policy} is a scripted "
                          "reference (pass a policy directory)")
    policy, space = None, args.action_space or "joint"
    image_size = args.image_size
    if args.policy not in POLICY_KINDS:  # a policy directory: load (or fail) before building the scene
        policy = load_checkpoint_policy(args.policy, args.task)
        space = args.action_space or getattr(policy, "action_space", "joint")
        require_same_space(policy, space, args.policy)
        if image_size is None:  # the resolution the policy's training data was rendered at
            image_size = policy_image_size(args.policy)
    image_size = DEFAULT_IMAGE_SIZE if image_size is None else image_size
    # Scripted policies do not look at images: render only for videos and for learned policies.
    config = SimConfig(image_size=image_size, render=args.video is not None or policy is not None,
                       max_steps=args.max_steps, action_space=space, task_version=args.task_version)
    from psr_train.temporal_ensemble import config_from_flag

    ensemble = config_from_flag(args.ensemble_decay)
    intervals, results = args.replan_interval, []
    with SimEnv(args.task, config) as env:
        if policy is None:
            policy = load_policy(args.policy, env)
        for replan in intervals:
            # Several intervals: each from a fresh fork (history, noise counter), as its own run would start.
            base = policy.fork() if len(intervals) > 1 and hasattr(policy, "fork") else policy
            name = args.policy
            if args.action_noise is not None:
                from psr_eval.sim.action_noise import ActionNoise, noisy_name

                base = ActionNoise(base, args.action_noise, period=replan)
                name = noisy_name(args.policy, args.action_noise, space)
            label = args.policy if len(intervals) == 1 else f"{args.policy}, R={replan}"
            video = args.video if args.video is None or len(intervals) == 1 else pathlib.Path(args.video) / f"R{replan}"
            bar = tqdm(total=args.episodes, desc=f"eval {args.task} [{label}]", unit="ep", file=sys.stderr)
            wins = [0]

            def progress(trial, bar=bar, wins=wins):
                wins[0] += trial.success
                bar.update(1)
                bar.set_postfix(success=f"{wins[0]}/{bar.n}")

            try:
                result = evaluate(
                    env, base, episodes=args.episodes, seed=args.seed, replan_interval=replan, ensemble=ensemble,
                    knockout=knockout, policy_name=name, video_dir=video, progress=progress,
                )
            finally:
                bar.close()
            results.append(result)
            lo, hi = result.wilson95
            at = "" if len(intervals) == 1 else f" R={replan}"
            sys.stdout.write(
                f"{result.task} [{result.policy}]{at}: {result.successes}/{len(result.trials)} = "
                f"{result.success_rate:.3f} (95% Wilson [{lo:.3f}, {hi:.3f}]; cameras {image_size} px)\n"
            )
    if args.out is not None:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        if len(intervals) == 1:
            doc = results[0].to_json() | {"task_version": args.task_version}
        else:
            doc = {"task": args.task, "policy": results[0].policy, "knockout": list(knockout),
                   "replan_intervals": list(intervals),
                   "results": [{"replan_interval": r, **res.to_json(), "task_version": args.task_version}
                               for r, res in zip(intervals, results, strict=True)],
                   "task_version": args.task_version}
        out.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


def _snapshot(args: argparse.Namespace) -> int:
    from psr_eval.sim.snapshot import write_snapshot

    for path in write_snapshot(args.task, args.out, seed=args.seed, step=args.step, image_size=args.image_size,
                               task_version=args.task_version):
        sys.stdout.write(f"{path}\n")
    return 0


def _intervals(value: str) -> tuple[int, ...]:
    """`R` or a comma list `R1,R2,...` of positive, distinct replan intervals."""
    try:
        out = tuple(int(v) for v in value.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or a comma list of them, got {value!r}") from None
    if any(n < 1 for n in out) or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"expected distinct positive integers, got {value!r}")
    return out


def _task_version_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task-version", type=int, choices=TASK_VERSIONS, default=2,
                        help="the task design: 2 (default) or 3, where touch decides (docs/sim_tasks.md)")


def register(subparsers: Any) -> None:
    from psr_train.knockout import add_knockout_flag
    from psr_train.temporal_ensemble import add_ensemble_flag

    sim = subparsers.add_parser("sim", help="simulation suite: generate demonstrations, evaluate policies")
    sub = sim.add_subparsers(dest="sim_command", required=True)

    gen = sub.add_parser("generate", help="expert demonstrations -> RLDS dataset + norm stats")
    gen.add_argument("--task", required=True, choices=TASK_NAMES)
    gen.add_argument("--episodes", required=True, type=positive_int, help="successful demonstrations to write")
    gen.add_argument("--out", required=True, help="dataset directory to create")
    gen.add_argument("--seed", type=int, default=0, help="first seed (attempt i uses seed + i)")
    gen.add_argument("--image-size", type=positive_int, default=DEFAULT_IMAGE_SIZE, help="camera image side P (pixels)")
    gen.add_argument("--heldout-fraction", type=float, default=0.1, help="per-task held-out fraction")
    gen.add_argument("--keep-failures", action="store_true", help="also write failed attempts")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    gen.add_argument("--action-space", choices=ACTION_SPACES, default="joint",
                     help="joint: absolute joint-position targets (rad); tcp_delta: tool-tip position deltas (m) "
                          "solved by IK in the env (default joint)")
    gen.add_argument("--inject-noise", type=nonnegative_float, default=None, metavar="SIGMA",
                     help="DART: execute the expert's action + N(0, SIGMA^2) on the arm channels (radians for joint, "
                          "metres for tcp_delta), one draw per --noise-period steps, and record the clean action; "
                          "failed attempts are kept")
    gen.add_argument("--noise-period", type=positive_int, default=10,
                     help="control steps per --inject-noise draw (default 10, a chunk executed open loop)")
    _task_version_flag(gen)
    gen.set_defaults(func=_generate)

    ev = sub.add_parser("eval", help="closed-loop success rate with a 95%% Wilson interval")
    ev.add_argument("--task", required=True, choices=TASK_NAMES)
    ev.add_argument("--policy", required=True, help="scripted | blind | proprio (no touch: constant offsets below the measured tip) | hold (stay at "
                         "the start pose) | PATH (a trained policy directory)")
    ev.add_argument("--episodes", required=True, type=positive_int)
    ev.add_argument("--seed", type=int, default=0, help="first seed (episode i uses seed + i)")
    ev.add_argument("--replan-interval", type=_intervals, default=(1,), metavar="R[,R2,...]",
                    help="actions executed per chunk; a comma list evaluates each on the same seeds")
    ev.add_argument("--image-size", type=positive_int, default=None,
                    help=f"camera image side P (default: a policy's training resolution, else {DEFAULT_IMAGE_SIZE})")
    ev.add_argument("--video", default=None, help="directory for one video per episode")
    ev.add_argument("--out", default=None, help="JSON file for the result")
    ev.add_argument("--max-steps", type=positive_int, default=None, help="episode step limit (default: the task's)")
    ev.add_argument("--action-noise", type=nonnegative_float, default=None, metavar="SIGMA",
                    help="add N(0, SIGMA^2) to every arm channel (radians for joint, metres for tcp_delta), "
                         "one draw per --replan-interval steps")
    ev.add_argument("--action-space", choices=ACTION_SPACES, default=None,
                    help="the env's action space (default: the policy's; joint for scripted|blind|hold, which run in "
                         "either); a policy of another space is refused")
    add_ensemble_flag(ev)
    add_knockout_flag(ev, "; a policy directory only")
    _task_version_flag(ev)
    ev.set_defaults(func=_eval)

    snap = sub.add_parser("snapshot", help="one PNG per camera of a task mid-episode (expert acting)")
    snap.add_argument("--task", required=True, choices=TASK_NAMES)
    snap.add_argument("--out", required=True, help="directory for <task>_<camera>.png")
    snap.add_argument("--seed", type=int, default=0)
    snap.add_argument("--step", type=int, default=45, help="expert control steps before the snapshot")
    snap.add_argument("--image-size", type=positive_int, default=DEFAULT_IMAGE_SIZE)
    _task_version_flag(snap)
    snap.set_defaults(func=_snapshot)
