"""The offset sweep behind `psr sim eval --policy proprio`: success of a constant offset below the measured tip.

    python bench/offset_sweep.py                                   # every task, seeds 20000.., 20 episodes
    python bench/offset_sweep.py --tasks press_fit_assembly --offsets 16,18,20,22 --episodes 40 --out sweep.json
    python bench/offset_sweep.py --task-version 3                  # the tasks v3 (docs/sim_tasks.md)

For every task and offset d (millimetres): `ProprioScript` with its contact offset set to d (on v2's
`plug_insertion`, one offset from the hover on: the descent's too) and the rest of the task's plan as in
`psr_eval.sim.experts.PROPRIO_PLANS`, over seeds seed..seed+N-1, render-free; successes of N, and on
`board_wiping` also per ink (the prompt names it, so the best constant offset may depend on it). The design
seeds are 20000+i (the default); `--constant` drops the plan's ramp and seat back-off (one offset after contact); the evaluation schedules are refused (10000+i informed the design, 50000+i is
run once, at the end).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import rollout
from psr_eval.sim.experts import PROPRIO_PLANS, ProprioScript
from psr_eval.sim.tasks import TASK_NAMES, TASK_VERSIONS

EVALUATION_SEEDS = ((10000, 20000), (50000, 60000))  # [lo, hi): never tuned on


def sweep_task(task: str, offsets_mm: list[float], episodes: int, seed: int, task_version: int,
               constant: bool = False) -> list[dict]:
    rows = []
    with SimEnv(task, SimConfig(render=False, task_version=task_version)) as env:
        for mm in offsets_mm:
            d = mm * 1e-3
            plan = dataclasses.replace(PROPRIO_PLANS[task, task_version], contact_offset=d)
            if (task, task_version) == ("plug_insertion", 2):
                plan = dataclasses.replace(plan, descend_offset=d)
            if constant:  # no ramp, no back-off at a seat: one offset after contact, all episode
                plan = dataclasses.replace(plan, ramp_rate=0.0, seat_travel=None)
            policy = ProprioScript(env.kinematics, task, plan)
            by_color: dict[str, list[int]] = {}
            failures: dict[str, int] = {}
            wins = 0
            t0 = time.perf_counter()
            for i in range(episodes):
                trial, _ = rollout(env, policy, seed + i)
                wins += trial.success
                color = getattr(env.episode.perception, "color", None)
                if color is not None:
                    by_color.setdefault(color, [0, 0])
                    by_color[color][0] += trial.success
                    by_color[color][1] += 1
                if not trial.success:
                    key = trial.failure.split(" ")[0] + " " + trial.failure.split(" ")[1] if trial.failure != "timeout" else "timeout"
                    failures[key] = failures.get(key, 0) + 1
            row = {"offset_mm": mm, "successes": wins, "episodes": episodes, "failures": failures,
                   "s_per_episode": (time.perf_counter() - t0) / episodes}
            if by_color:
                row["by_color"] = {c: {"successes": s, "episodes": n} for c, (s, n) in sorted(by_color.items())}
            rows.append(row)
            colors = "  " + " ".join(f"{c} {s}/{n}" for c, (s, n) in sorted(by_color.items())) if by_color else ""
            print(f"{task:20s} v{task_version} offset {mm:5.1f} mm: {wins:3d}/{episodes}{colors}  failures {failures}",
                  flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=",".join(TASK_NAMES), help="comma list")
    ap.add_argument("--offsets", default=None, help="comma list of offsets in mm (default: per task)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=20000, help="first seed (design seeds: 20000+i)")
    ap.add_argument("--task-version", type=int, default=2, choices=TASK_VERSIONS)
    ap.add_argument("--constant", action="store_true",
                    help="the pure constant offset: no ramp to it and no back-off at a seat the tip's travel shows")
    ap.add_argument("--out", default=None, help="also write the table as JSON")
    args = ap.parse_args()
    for lo, hi in EVALUATION_SEEDS:
        if args.seed < hi and args.seed + args.episodes > lo:
            sys.stderr.write(f"seeds {args.seed}..{args.seed + args.episodes - 1} overlap the evaluation schedule "
                             f"{lo}..{hi - 1}: sweep on design seeds (20000+i)\n")
            return 2
    defaults = {
        "plug_insertion": [0.5, 1, 2, 3, 4, 6, 8, 10],
        "board_wiping": [2, 3, 4, 5, 6, 7, 8, 10],
        "press_fit_assembly": [12, 14, 16, 18, 19, 20, 21, 22, 24],
    }
    report = {"seeds": [args.seed, args.seed + args.episodes - 1], "task_version": args.task_version,
              "constant": args.constant, "tasks": {}}
    for task in args.tasks.split(","):
        if task not in TASK_NAMES:
            sys.stderr.write(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}\n")
            return 2
        offsets = [float(v) for v in args.offsets.split(",")] if args.offsets else defaults[task]
        report["tasks"][task] = sweep_task(task, offsets, args.episodes, args.seed, args.task_version, args.constant)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
