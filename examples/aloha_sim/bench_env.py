"""Checks the example's env against gym-aloha's own and times it; runs in the example's environment.

    python examples/aloha_sim/bench_env.py [--steps 100] [--image-size 240x320]

For each task and two seeds: `gym.make("gym_aloha/...", max_episode_steps=400)` and `AlohaSim(joint)` are
reset with the same seed and stepped with the same actions (a scripted demonstration's joint targets);
the joint positions (gym-aloha's `agent_pos`) and rewards must agree exactly (the added F/T sites and
sensors are passive), and the top camera renders (shadows off here, on in gym-aloha: the images differ
in shading only, reported as a mean absolute difference). Then it times physics steps, renders of the
three cameras and the F/T and effort read-outs. Prints one JSON line per check; exit 1 on a mismatch.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--image-size", default="240x320")
    args = p.parse_args()
    h, w = (int(v) for v in args.image_size.split("x"))

    import gym_aloha  # noqa: F401  (registers the envs)
    import gymnasium as gym
    from aloha_env import AlohaSim, EnvConfig
    from demonstrate import make_envs, scripted_joint_trajectory

    ok = True
    for task, env_id in (("insertion", "gym_aloha/AlohaInsertion-v0"), ("transfer_cube", "gym_aloha/AlohaTransferCube-v0")):
        mocap, _, _ = make_envs(task, None)
        ours = AlohaSim(EnvConfig(task, "joint", image_size=(480, 640), cameras=("top",)))
        theirs = gym.make(env_id, obs_type="pixels_agent_pos", max_episode_steps=400)
        for seed in (3, 4):
            actions, _ = scripted_joint_trajectory(mocap, seed)
            obs_t, _ = theirs.reset(seed=seed)
            obs_o = ours.reset(seed)
            worst, rewards_equal = float(np.abs(obs_t["agent_pos"] - obs_o["qpos"]).max()), True
            img_diff = float(np.abs(obs_t["pixels"]["top"].astype(int) - obs_o["images"]["top"].astype(int)).mean())
            for a in actions[: args.steps]:
                obs_t, r_t, *_ = theirs.step(a)
                obs_o, r_o = ours.step(a)
                worst = max(worst, float(np.abs(obs_t["agent_pos"] - obs_o["qpos"]).max()))
                rewards_equal &= float(r_t) == r_o
            row = {"check": "same physics as gym.make", "task": task, "seed": seed, "steps": args.steps,
                   "max_abs_qpos_diff": worst, "rewards_equal": rewards_equal,
                   "top_image_mean_abs_diff_at_reset": round(img_diff, 2)}
            ok &= worst == 0.0 and rewards_equal
            print(json.dumps(row), flush=True)
        theirs.close()

        env = AlohaSim(EnvConfig(task, "joint", image_size=(h, w)))
        blind = AlohaSim(EnvConfig(task, "joint", image_size=None))
        for name, e in (("physics + F/T + effort", blind), (f"physics + 3 cameras at {h}x{w}", env)):
            e.reset(0)
            t = time.perf_counter()
            for a in actions[:50]:
                obs, _ = e.step(a)
            dt = (time.perf_counter() - t) / 50
            print(json.dumps({"check": "timing", "task": task, "what": name, "ms_per_step": round(1e3 * dt, 2),
                              "ft": np.round(obs["ft"], 3).tolist()[:3], "effort": np.round(obs["effort"], 3).tolist()[:3]}),
                  flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
