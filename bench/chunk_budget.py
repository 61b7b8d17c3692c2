"""The error budget of a chunked policy executed open loop, in either action space.

    python bench/chunk_budget.py --task plug_insertion --action-space tcp_delta --sigmas 0,0.0005,0.001
    python bench/chunk_budget.py --task plug_insertion --action-space joint --sigmas 0,0.002,0.005 --out b.json

`psr sim eval --policy scripted --action-noise SIGMA` perturbs the expert, which still closes the loop every
step (its force regulation reacts to the offset within the chunk). A learned policy does not: it executes its
chunk open loop. This bench emulates a *perfect* chunk predictor that errs by one offset per chunk: every
`--chunk` steps the clean expert is rolled forward `--chunk` steps in an exact copy of the episode
(`SimEnv.copy_state_from`), and those actions plus one N(0, SIGMA^2) draw (`ActionNoise.offset`: radians on
the arm joints in `joint`, metres on the tool-tip channels in `tcp_delta`) are executed open loop in the
real episode. In `joint` the offset stays a constant target offset over the chunk; in `tcp_delta` each
action is relative to the TCP measured at the step it runs at, so an offset held over an open-loop chunk
accumulates. SIGMA = 0 reproduces the closed-loop expert exactly (checked: `max_oracle_deviation` = 0).
Seeds 20000 + i by default (never the evaluation schedule's 10000 + i).
"""

from __future__ import annotations

import argparse
import copy
import json
import pathlib

import numpy as np
from psr_eval.sim.action_noise import ActionNoise
from psr_eval.sim.cartesian import ACTION_SPACES
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import wilson_interval
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.tasks import TASK_NAMES


def episode(env: SimEnv, shadow: SimEnv, sigma: float, seed: int, chunk: int) -> tuple[bool, str | None, float]:
    """(success, failure, max |oracle action - live expert action|) of one open-loop chunked episode."""
    expert = make_scripted_policy(env.task.name, "scripted", env.kinematics, env.action_space)
    noise = ActionNoise(expert, sigma, period=chunk)
    obs = env.reset(seed)
    noise.reset(env.episode)  # resets the expert too
    plan: list[np.ndarray] = []
    step, done, info, deviation = 0, False, {}, 0.0
    while not done:
        if step % chunk == 0:  # the perfect chunk: the clean expert rolled forward from the true state
            shadow.copy_state_from(env)
            twin = copy.deepcopy(expert, {id(env.kinematics): shadow.kinematics})
            look, plan = obs, []
            for _ in range(chunk):
                plan.append(twin.infer({**look, "prompt": ""})["actions"][0])
                r = shadow.step(plan[-1])
                look = r.observation
                if r.terminated or r.truncated:
                    break
        # The real expert follows the real observations (its phase logic), so the next chunk starts from it.
        live = expert.infer({**obs, "prompt": ""})["actions"][0]
        i = step % chunk
        if i < len(plan):
            deviation = max(deviation, float(np.abs(live - plan[i]).max()))
        action = plan[min(i, len(plan) - 1)].astype(np.float64) + noise.offset(step)
        r = env.step(action.astype(np.float32))
        obs, info, step = r.observation, r.info, step + 1
        done = r.terminated or r.truncated
    return bool(info["success"]), info["failure"], deviation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", choices=TASK_NAMES, default="plug_insertion")
    ap.add_argument("--action-space", choices=ACTION_SPACES, default="joint")
    ap.add_argument("--sigmas", default="0,0.002,0.005", help="comma-separated; radians (joint) or metres (tcp_delta)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=20000)
    ap.add_argument("--chunk", type=int, default=10, help="actions executed open loop per chunk")
    ap.add_argument("--out", default=None, help="JSON file for the rows")
    args = ap.parse_args()
    cfg = SimConfig(render=False, action_space=args.action_space)
    rows = []
    with SimEnv(args.task, cfg) as env, SimEnv(args.task, cfg) as shadow:
        for sigma in (float(s) for s in args.sigmas.split(",")):
            res = [episode(env, shadow, sigma, args.seed + i, args.chunk) for i in range(args.episodes)]
            wins = sum(ok for ok, _, _ in res)
            failures: dict[str, int] = {}
            for ok, why, _ in res:
                if not ok:
                    key = "timeout" if why is None else ("force limit" if why.startswith("peak force") else why)
                    failures[key] = failures.get(key, 0) + 1
            row = {"task": args.task, "action_space": args.action_space, "sigma": sigma, "chunk": args.chunk,
                   "successes": wins, "episodes": len(res), "wilson95": list(wilson_interval(wins, len(res))),
                   "failures": failures}
            if sigma == 0:
                row["max_oracle_deviation"] = max(d for _, _, d in res)
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
