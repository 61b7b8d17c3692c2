"""Simulation-suite numbers: scripted vs blind success per task, and the cost of generating demonstrations.

    python bench/sim.py                      # 50 seeds per task and policy, 10 generated episodes per task
    python bench/sim.py --seeds 20 --gen-episodes 4 --out sim_bench.json

For every task: the force-aware expert's and the blind policy's success over seeds 0..N-1 with 95%
Wilson intervals (render-free, the scripted policies do not look at images; also seconds per evaluated
episode), and seconds per generated demonstration at 128 px: the expert rollout with three cameras
rendered every step, and the full `psr sim generate` path (rollouts + the RLDS writer + norm stats).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import tempfile
import time

from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import evaluate
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.generate import expert_episodes
from psr_eval.sim.tasks import TASK_NAMES

from psr_jax.data.rlds import write_dataset


def success_rates(task: str, seeds: int) -> dict:
    rows = {}
    with SimEnv(task, SimConfig(render=False)) as env:
        for kind in ("scripted", "blind"):
            t0 = time.perf_counter()
            res = evaluate(env, make_scripted_policy(task, kind, env.kinematics), episodes=seeds, seed=0, policy_name=kind)
            dt = time.perf_counter() - t0
            failures: dict[str, int] = {}
            for t in res.trials:
                if not t.success:
                    key = "force limit" if t.failure.startswith(("peak force", "sustained force")) else t.failure
                    failures[key] = failures.get(key, 0) + 1
            rows[kind] = {
                "successes": res.successes, "trials": len(res.trials), "success_rate": res.success_rate,
                "wilson95": list(res.wilson95), "s_per_episode": dt / seeds, "failures": failures,
                "mean_steps": sum(t.steps for t in res.trials) / seeds,
            }
    return rows


def generation_cost(task: str, episodes: int, image_size: int) -> dict:
    t0 = time.perf_counter()
    eps = list(expert_episodes(task, episodes=episodes, seed=1000, image_size=image_size))
    rollout_s = (time.perf_counter() - t0) / episodes
    steps = sum(len(e["steps"]["action"]) for e in eps) / episodes
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        write_dataset(pathlib.Path(tmp) / "ds", expert_episodes(task, episodes=episodes, seed=1000, image_size=image_size),
                      name=f"bench_{task}")
        full_s = (time.perf_counter() - t0) / episodes
    return {"episodes": episodes, "image_size": image_size, "mean_steps": steps, "rollout_s_per_episode": rollout_s,
            "generate_s_per_episode": full_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--gen-episodes", type=int, default=10)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--tasks", nargs="*", default=list(TASK_NAMES))
    ap.add_argument("--out", default=None, help="also write the numbers as JSON")
    args = ap.parse_args()
    report = {}
    for task in args.tasks:
        report[task] = {"success": success_rates(task, args.seeds),
                        "generation": generation_cost(task, args.gen_episodes, args.image_size)}
        r, g = report[task]["success"], report[task]["generation"]
        for kind in ("scripted", "blind"):
            lo, hi = r[kind]["wilson95"]
            print(f"{task:20s} {kind:8s} {r[kind]['successes']:3d}/{r[kind]['trials']} = {r[kind]['success_rate']:.2f} "
                  f"[{lo:.3f}, {hi:.3f}]  {r[kind]['s_per_episode']:.2f} s/ep (no render)  failures {r[kind]['failures']}",
                  flush=True)
        print(f"{task:20s} generate {g['image_size']} px: {g['mean_steps']:.0f} steps/ep, rollout {g['rollout_s_per_episode']:.2f} s/ep, "
              f"with writer {g['generate_s_per_episode']:.2f} s/ep", flush=True)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
