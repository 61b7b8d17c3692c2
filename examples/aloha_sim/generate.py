"""Scripted ALOHA sim demonstrations as a LeRobot dataset (the schema of LeRobot's aloha_sim_*_scripted).

    python examples/aloha_sim/generate.py --task insertion|transfer_cube --episodes N --seed S --out DIR
                                          [--image-size 480x640] [--codec h264|av1] [--max-attempts M]

Attempt a (a = 0, 1, ...) starts from gym-aloha's pose for seed S + a. Each attempt runs the scripted
waypoint plan in the mocap env, replays its joint trajectory (400 steps, 50 Hz) in the joint-controlled
env and is kept only if the replay reaches reward 4; a kept attempt is replayed once more with the three
cameras rendering (the physics is the same: rendering does not touch it) and written as the next episode.
It stops after N kept episodes or M attempts (default 10 N). DIR/generate_report.json records the
attempts, the kept seeds, the failures' best rewards and the wall times. `--check-only` runs and checks
the attempts without rendering or writing (the attempts per kept episode, in seconds).

Runs in the example's environment (README.md), never in the project's.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW (e.g. 480x640), got {text!r}") from None
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"image size {text} is too small (at least 16x16)")
    return h, w


def positive(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def episode_frames(frames: list[dict], actions: np.ndarray) -> dict[str, np.ndarray]:
    """The recorded replay (observation before each step) and its actions -> the writer's feature arrays."""
    out = {"observation.state": np.stack([f["qpos"] for f in frames]).astype(np.float32),
           "action": np.asarray(actions, np.float32),
           "observation.ft": np.stack([f["ft"] for f in frames]).astype(np.float32),
           "observation.effort": np.stack([f["effort"] for f in frames]).astype(np.float32)}
    for cam in ("top", "left_wrist", "right_wrist"):
        out[f"observation.images.{cam}"] = np.stack([f["images"][cam] for f in frames])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, choices=("insertion", "transfer_cube"))
    p.add_argument("--episodes", required=True, type=positive)
    p.add_argument("--seed", required=True, type=int)
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--image-size", type=parse_size, default=(480, 640), metavar="HxW",
                   help="every camera's size (default 480x640, the public datasets')")
    p.add_argument("--codec", choices=("h264", "av1"), default="h264")
    p.add_argument("--max-attempts", type=positive, default=None)
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run in DIR (its generate_report.json: attempts and kept seeds so far)")
    p.add_argument("--check-only", action="store_true",
                   help="run and check the demonstrations without rendering or writing a dataset (DIR gets the report)")
    args = p.parse_args(argv)
    if (args.out / "meta" / "info.json").exists() and not args.resume:
        print(f"generate.py: {args.out} already holds a dataset; pick another --out (or --resume)", file=sys.stderr)
        return 2

    from demonstrate import demonstrate, make_envs, replay
    from lerobot_writer import LeRobotWriter
    from tqdm import tqdm

    mocap, blind, camera = make_envs(args.task, None if args.check_only else args.image_size)
    writer = None if args.check_only else LeRobotWriter(args.out, args.task, image_size=args.image_size, codec=args.codec,
                                                        resume=args.resume)
    max_attempts = args.max_attempts or 10 * args.episodes
    report = {"task": args.task, "check_only": args.check_only, "seed": args.seed, "episodes_asked": args.episodes,
              "attempts": 0, "kept_seeds": [], "failed": [], "image_size": list(args.image_size), "codec": args.codec, "steps": 400}
    previous = args.out / "generate_report.json"
    if args.resume and previous.is_file():  # attempts continue from the last seed tried
        done = json.loads(previous.read_text())
        if (done["task"], done["seed"]) != (args.task, args.seed):
            print(f"generate.py: {previous} is for --task {done['task']} --seed {done['seed']}", file=sys.stderr)
            return 2
        report |= {k: done[k] for k in ("attempts", "kept_seeds", "failed")}
        report["previous_wall_s"] = done.get("wall_s_so_far", done.get("wall_s"))
        if writer is not None and len(writer.episodes) != len(report["kept_seeds"]):
            print(f"generate.py: {args.out} holds {len(writer.episodes)} episodes, its report {len(report['kept_seeds'])}",
                  file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    t_script = t_record = 0.0
    bar = tqdm(total=args.episodes, initial=len(report["kept_seeds"]), desc=f"{args.task} episodes", file=sys.stderr)
    while len(report["kept_seeds"]) < args.episodes and report["attempts"] < max_attempts:
        seed = args.seed + report["attempts"]
        report["attempts"] += 1
        t = time.perf_counter()
        demo = demonstrate(mocap, blind, seed)
        t_script += time.perf_counter() - t
        if not demo.success:
            report["failed"].append({"seed": seed, "mocap_reward": demo.mocap_reward, "replay_reward": demo.replay_reward})
            bar.set_postfix(attempts=report["attempts"])
            continue
        if args.check_only:
            report["kept_seeds"].append(seed)
            bar.update(1)
            continue
        t = time.perf_counter()
        best, frames = replay(camera, seed, demo.actions, record=True)
        if best != demo.replay_reward:
            raise RuntimeError(f"seed {seed}: the rendered replay reached reward {best}, the blind one {demo.replay_reward}")
        writer.add_episode(episode_frames(frames, demo.actions))
        t_record += time.perf_counter() - t
        report["kept_seeds"].append(seed)
        writer.finalize()  # the meta files after every episode: an interrupted run leaves a readable dataset
        report["wall_s_so_far"] = round(time.perf_counter() - t0, 1)
        (args.out / "generate_report.json").write_text(json.dumps(report, indent=2))
        bar.update(1)
        bar.set_postfix(attempts=report["attempts"])
    bar.close()
    kept = len(report["kept_seeds"])
    report |= {"kept": kept, "attempts_per_kept_episode": round(report["attempts"] / kept, 3) if kept else None,
               "wall_s": round(time.perf_counter() - t0, 1), "script_and_check_s": round(t_script, 1),
               "render_and_write_s": round(t_record, 1)}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "generate_report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if k not in ("failed", "kept_seeds")}))
    if kept < args.episodes:
        print(f"generate.py: only {kept} of {args.episodes} episodes succeeded in {report['attempts']} attempts",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
