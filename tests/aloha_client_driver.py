"""Runs examples/aloha_sim/eval.py's loop with openpi-client against `psr serve`, in the client's virtualenv.

    python aloha_client_driver.py --port P --frames IN.npz --plan PLAN.json --out OUT.json

IN.npz holds a stand-in env's observations, frame t as "t{t}/{key}" (the example's observation keys:
images/top, images/left_wrist, images/right_wrist, qpos, effort, ft) and "prompt". PLAN.json is a list of
episodes {"seed", "replan_interval", "ensemble_decay", "max_steps", "success_step"}: the stand-in env
replays the frames from 0 (step t's observation is frame t + 1) and rewards 4 after step `success_step`
(null: never). OUT.json: per episode the rollout's result (executed actions as lists).
"""

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "examples" / "aloha_sim"))
import eval as aloha_eval  # noqa: E402  (the example's module: numpy and openpi-client only)


class StandInEnv:
    def __init__(self, frames, success_step):
        self.frames, self.success_step, self.t = frames, success_step, 0

    def reset(self, seed):
        self.t = 0
        return self.frames[0]

    def step(self, action):
        self.t += 1
        reward = 4.0 if self.success_step is not None and self.t >= self.success_step else 1.0
        return self.frames[min(self.t, len(self.frames) - 1)], reward


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--frames", required=True)
    p.add_argument("--plan", required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    data = np.load(a.frames)
    n = 1 + max(int(k.split("/")[0][1:]) for k in data.files if k.startswith("t"))
    frames = []
    for t in range(n):
        f = {"images": {}}
        for k in data.files:
            if k.startswith(f"t{t}/"):
                key = k.split("/", 1)[1]
                if key.startswith("images/"):
                    f["images"][key.split("/")[1]] = data[k]
                else:
                    f[key] = data[k]
        frames.append(f)
    policy = aloha_eval.WebsocketPolicy(f"ws://127.0.0.1:{a.port}")
    out = []
    for ep in json.loads(pathlib.Path(a.plan).read_text()):
        env = StandInEnv(frames, ep["success_step"])
        r = aloha_eval.rollout(env, policy, ep["seed"], replan_interval=ep["replan_interval"],
                               ensemble_decay=ep["ensemble_decay"], max_steps=ep["max_steps"], prompt=str(data["prompt"]))
        out.append(r | {"actions": r["actions"].tolist()})
    pathlib.Path(a.out).write_text(json.dumps({"episodes": out, "cameras": policy.cameras}))


if __name__ == "__main__":
    main()
