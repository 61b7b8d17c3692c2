"""Closed-loop success on the ALOHA sim tasks: a policy behind `psr serve` (openpi-client) or the scripted reference.

    python examples/aloha_sim/eval.py --task insertion|transfer_cube --policy scripted|ws://HOST:PORT
                                      --episodes N --seed S --out FILE [--replan-interval R] [--ensemble-decay M]
                                      [--image-size 480x640] [--max-steps 400]

Episode i starts from gym-aloha's pose for seed S + i and runs at the env's 50 Hz for at most 400 steps
(ACT's and LeRobot's episode length); it succeeds as gym-aloha scores it: the step reward reaches 4
(insertion: the peg touches the socket's pin; transfer cube: the left gripper holds the cube off the
table), which ends the episode (gym-aloha's `terminated`).

Chunk execution, as `psr sim eval` does it: the policy returns a chunk of k joint targets; the first
min(R, k) are executed open loop (R = --replan-interval, default 1), then the policy is asked again. Every
observation that is not sent for inference is sent as an `observe_only` frame, so the server's sensor
history holds every control step. With --ensemble-decay M the chunks are temporally ensembled here, in
the client (ACT): for each step, the weighted mean over every chunk that covers it of its target for that
step, weights exp(-M i) with i = 0 the oldest chunk; a query and an observed frame each advance the clock
one step. (Serve the policy WITHOUT `psr serve --ensemble-decay`, or the chunks are ensembled twice.)

A request to the server: the cameras its metadata names (base_0_rgb <- top, left_wrist_0_rgb <- left_wrist,
right_wrist_0_rgb <- right_wrist), "prompt" (the task's LeRobot text), "joint_state" (qpos, 14),
"joint_effort" (14) and "ft" (12), one frame each. `--policy scripted` runs the demonstrator
(generate.py's scripted plan, run in the mocap env from the same pose) and replays its joint trajectory as
one 400-step chunk: the reference success rate.

FILE gets {"successes", "episodes", "success_rate", "wilson95": [lo, hi], ...} and one row per episode.
The loop (`rollout`) takes any env with reset(seed) -> obs and step(action) -> (obs, reward), so tests
run it against a stand-in env without gym-aloha.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

MAX_REWARD = 4
EPISODE_STEPS = 400
CAMERA_SOURCES = {"base_0_rgb": "top", "left_wrist_0_rgb": "left_wrist", "right_wrist_0_rgb": "right_wrist"}
TASK_TEXT = {"insertion": "Insert the peg into the socket.",
             "transfer_cube": "Pick up the cube with the right arm and transfer it to the left arm."}


def wilson95(successes: int, n: int) -> list[float]:
    """The 95% Wilson score interval of a success rate."""
    if n == 0:
        return [0.0, 1.0]
    z = 1.959963984540054
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


class TemporalEnsembler:
    """ACT's temporal ensemble of overlapping chunks on a control-step clock (module docstring)."""

    def __init__(self, decay: float):
        if not (math.isfinite(decay) and decay >= 0):
            raise ValueError(f"--ensemble-decay must be a finite number >= 0, got {decay}")
        self.decay = decay
        self.reset()

    def reset(self) -> None:
        self.step = 0
        self.chunks: list[tuple[int, np.ndarray]] = []  # (query step, float64[k, J]), oldest first

    def observe(self) -> None:
        self.step += 1

    def update(self, chunk: np.ndarray, rows: int | None = None) -> np.ndarray:
        """Stores the chunk queried now; returns row i = the ensembled target of step now + i, for the
        first `rows` rows (default all; the loop asks only for the ones it executes before the next query)."""
        t = self.step
        chunk = np.asarray(chunk, np.float64)
        self.chunks = [(q, c) for q, c in self.chunks if q + len(c) > t] + [(t, chunk)]
        out = []
        for s in range(t, t + min(len(chunk), rows or len(chunk))):
            preds = [c[s - q] for q, c in self.chunks if q <= s < q + len(c)]
            w = np.exp(-self.decay * np.arange(len(preds)))
            out.append((w / w.sum()) @ np.stack(preds))
        self.step += 1
        return np.stack(out).astype(np.float32)


def rollout(env: Any, policy: Any, seed: int, *, replan_interval: int = 1, ensemble_decay: float | None = None,
            max_steps: int = EPISODE_STEPS, prompt: str = "") -> dict[str, Any]:
    """One episode of `env` under `policy` (`infer(obs) -> {"actions": [k, J]}`, optional `observe(obs)`,
    `reset(seed)`); returns {"seed", "success", "max_reward", "steps", "infer_calls", "actions"}."""
    if replan_interval < 1:
        raise ValueError(f"--replan-interval must be >= 1, got {replan_interval}")
    ensembler = TemporalEnsembler(ensemble_decay) if ensemble_decay is not None else None
    obs = env.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset(seed)
    queue: list[np.ndarray] = []
    calls, steps, best, executed = 0, 0, 0.0, []
    while steps < max_steps:
        if not queue:
            chunk = np.asarray(policy.infer(obs, prompt)["actions"], np.float32)
            if chunk.ndim != 2 or chunk.shape[0] < 1 or not np.isfinite(chunk).all():
                raise ValueError(f"infer call {calls}: expected finite actions [k, J], got shape {chunk.shape}")
            calls += 1
            if ensembler is not None:
                chunk = ensembler.update(chunk, rows=replan_interval)
            queue = list(chunk[: min(replan_interval, len(chunk))])
        action = queue.pop(0)
        obs, reward = env.step(action)
        executed.append(np.asarray(action, np.float32))
        steps += 1
        best = max(best, float(reward))
        if best >= MAX_REWARD:
            break  # gym-aloha's `terminated`: success
        if queue and steps < max_steps:
            if ensembler is not None:
                ensembler.observe()
            if hasattr(policy, "observe"):
                policy.observe(obs)
    return {"seed": int(seed), "success": best >= MAX_REWARD, "max_reward": best, "steps": steps,
            "infer_calls": calls, "actions": np.stack(executed)}


class WebsocketPolicy:
    """A `psr serve` policy through openpi-client's `WebsocketClientPolicy` (module docstring)."""

    def __init__(self, url: str):
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        host, _, port = url.removeprefix("ws://").rstrip("/").rpartition(":")
        self.client = WebsocketClientPolicy(host=host or "127.0.0.1", port=int(port))
        self.metadata = self.client.get_server_metadata()
        spec = self.metadata.get("observation", {}) if isinstance(self.metadata, Mapping) else {}
        self.cameras = [c for c in CAMERA_SOURCES if c in spec] or ["base_0_rgb"]

    @staticmethod
    def sensors(obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        return {"joint_state": np.asarray(obs["qpos"], np.float32), "joint_effort": np.asarray(obs["effort"], np.float32),
                "ft": np.asarray(obs["ft"], np.float32)}

    def reset(self, seed: int) -> None:
        self.client.infer({"reset": True})

    def infer(self, obs: Mapping[str, Any], prompt: str) -> dict[str, Any]:
        images = {cam: np.asarray(obs["images"][CAMERA_SOURCES[cam]], np.uint8) for cam in self.cameras}
        return self.client.infer({**images, "prompt": prompt, **self.sensors(obs)})

    def observe(self, obs: Mapping[str, Any]) -> None:
        self.client.infer({"observe_only": True, **self.sensors(obs)})


class ScriptedReference:
    """The demonstrator as a policy: at reset, the scripted plan for the episode's seed in the mocap env;
    its joint trajectory is returned as one chunk from the current step on."""

    def __init__(self, task: str):
        from aloha_env import AlohaSim, EnvConfig
        from demonstrate import scripted_joint_trajectory

        self.mocap = AlohaSim(EnvConfig(task, "mocap", image_size=None))
        self.plan = scripted_joint_trajectory
        self.trajectory = np.zeros((0, 14), np.float32)
        self.step = 0

    def reset(self, seed: int) -> None:
        self.trajectory, _ = self.plan(self.mocap, seed)
        self.step = 0

    def infer(self, obs: Mapping[str, Any], prompt: str) -> dict[str, Any]:
        chunk = self.trajectory[min(self.step, len(self.trajectory) - 1):]
        self.step += 1
        return {"actions": chunk}

    def observe(self, obs: Mapping[str, Any]) -> None:
        self.step += 1


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW, got {text!r}") from None
    return h, w


def _positive(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return v


def _decay(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return v


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n, k = len(rows), sum(bool(r["success"]) for r in rows)
    return {"successes": k, "episodes": n, "success_rate": k / n if n else 0.0, "wilson95": wilson95(k, n)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, choices=tuple(TASK_TEXT))
    p.add_argument("--policy", required=True, help="scripted, or ws://HOST:PORT of `psr serve`")
    p.add_argument("--episodes", required=True, type=_positive)
    p.add_argument("--seed", required=True, type=int)
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--replan-interval", type=_positive, default=1, metavar="R")
    p.add_argument("--ensemble-decay", type=_decay, default=None, metavar="M")
    p.add_argument("--image-size", type=_size, default=(480, 640), metavar="HxW",
                   help="camera size sent to the policy (default 480x640, gym-aloha's)")
    p.add_argument("--max-steps", type=_positive, default=EPISODE_STEPS)
    args = p.parse_args(argv)
    if args.policy != "scripted" and not args.policy.startswith("ws://"):
        print(f"eval.py: --policy must be 'scripted' or ws://HOST:PORT, got {args.policy!r}", file=sys.stderr)
        return 2
    from aloha_env import AlohaSim, EnvConfig
    from dm_control.rl.control import PhysicsError
    from tqdm import tqdm

    scripted = args.policy == "scripted"
    env = AlohaSim(EnvConfig(args.task, "joint", image_size=None if scripted else args.image_size))
    try:
        policy = ScriptedReference(args.task) if scripted else WebsocketPolicy(args.policy)
    except (ConnectionError, OSError) as e:
        print(f"eval.py: cannot reach the policy server {args.policy}: {e}", file=sys.stderr)
        return 2
    rows, t0 = [], time.perf_counter()
    for i in tqdm(range(args.episodes), desc=f"{args.task} episodes", file=sys.stderr):
        t = time.perf_counter()
        try:
            row = rollout(env, policy, args.seed + i, replan_interval=args.replan_interval,
                          ensemble_decay=args.ensemble_decay, max_steps=args.max_steps, prompt=TASK_TEXT[args.task])
            row.pop("actions")
        except PhysicsError as e:  # the simulation diverged (MuJoCo's bad-acceleration check): a failed episode
            row = {"seed": args.seed + i, "success": False, "max_reward": None, "error": f"physics diverged: {e}"}
        rows.append(row | {"wall_s": round(time.perf_counter() - t, 2)})
    result = {**summary(rows), "task": args.task, "policy": args.policy, "seed": args.seed,
              "replan_interval": args.replan_interval, "ensemble_decay": args.ensemble_decay,
              "max_steps": args.max_steps, "wall_s": round(time.perf_counter() - t0, 1), "per_episode": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("task", "policy", "successes", "episodes", "success_rate", "wilson95", "wall_s")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
