"""Closed-loop evaluation of a policy in the simulation suite, with success statistics.

A policy is anything with an openpi-style `infer(observation) -> {"actions": chunk}`, chunk a float
array (k, J) of joint-position targets (k >= 1 steps, J = `env.action_dim`); an optional
`reset(episode: EpisodeInfo)` is called at the start of every episode (scripted policies read their
camera-level estimate from it; a learned policy may ignore it). The observation it gets is the env's
(see `env.py`) plus `prompt`, the episode's language instruction (openpi's key). An optional
`observe(observation)` is called with every observation that is not passed to `infer` (the steps run
from a queued chunk), so a policy that keeps a sensor history sees every frame.

Replanning: the first `min(replan_interval, k)` actions of each chunk are executed, then the policy is
asked again (openpi's "action chunking with a replan interval"; replan_interval = 1 is fully closed
loop, replan_interval >= k executes whole chunks). With `ensemble` (a `psr_train.temporal_ensemble.EnsembleConfig`)
the policy is wrapped in `EnsembledPolicy`: each chunk it returns is the temporal ensemble (ACT) of every
stored chunk for those steps, so the executed rows are ACT's per-step exponentially weighted mean over the
overlapping chunks (off, the default: the chunks as the policy returns them). With `knockout` (stream names of
`psr_train.knockout`: effort, ft, images) the policy is wrapped in `KnockoutPolicy`: in every episode the named
inputs reach it stuck at their values at the episode's first step (a sensor that died before contact), and
the result records them (`knockout`, sorted; [] when none).

Episode i of an evaluation uses seed `seed + i`; its task parameters, start pose and sensor noise are
functions of that seed alone, so two policies evaluated from the same seed see the same trials.

Success statistics: the 95% Wilson score interval for s successes in n trials, z = 1.95996...:
    centre = (p + z^2 / 2n) / (1 + z^2 / n),  half = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n),
with p = s / n. Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0 or n.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from psr_eval.sim.env import SimEnv
from psr_eval.sim.robot import CAMERAS
from psr_train.knockout import KnockoutPolicy, knockout_name, parse_knockout

if TYPE_CHECKING:
    from psr_train.temporal_ensemble import EnsembleConfig

Z95 = 1.959963984540054  # the 97.5% quantile of the standard normal


class Policy(Protocol):
    def infer(self, observation: dict[str, Any]) -> dict[str, Any]: ...


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (lo, hi) for `successes` out of `trials` (see the module docstring)."""
    if trials <= 0:
        raise ValueError(f"wilson_interval: trials must be positive, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # At s = 0 (s = n) the lower (upper) bound is exactly 0 (1); say so instead of a rounding residue.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


@dataclasses.dataclass(frozen=True)
class Trial:
    """One evaluated episode."""

    seed: int
    success: bool
    steps: int
    failure: str | None  # the task's failure reason, "timeout", or None on success
    infer_calls: int
    metrics: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "success": self.success,
            "steps": self.steps,
            "failure": self.failure,
            "infer_calls": self.infer_calls,
            "metrics": {k: float(v) for k, v in self.metrics.items()},
        }


@dataclasses.dataclass(frozen=True)
class EvalResult:
    task: str
    policy: str
    trials: tuple[Trial, ...]
    knockout: tuple[str, ...] = ()  # the inputs stuck at their first-step values (psr_train.knockout)

    @property
    def successes(self) -> int:
        return sum(t.success for t in self.trials)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.trials)

    @property
    def wilson95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, len(self.trials))

    def to_json(self) -> dict[str, Any]:
        """Exactly {"task", "policy", "knockout": [stream, ...], "success_rate", "wilson95": [lo, hi], "trials": [...]}."""
        lo, hi = self.wilson95
        return {
            "task": self.task,
            "policy": self.policy,
            "knockout": list(self.knockout),
            "success_rate": self.success_rate,
            "wilson95": [lo, hi],
            "trials": [t.to_json() for t in self.trials],
        }


@dataclasses.dataclass
class Recording:
    """Per-step observations (before the action), actions and rewards of one rollout."""

    observations: list[dict[str, np.ndarray]] = dataclasses.field(default_factory=list)
    actions: list[np.ndarray] = dataclasses.field(default_factory=list)
    rewards: list[float] = dataclasses.field(default_factory=list)
    terminated: bool = False


def _check_chunk(result: Any, action_dim: int, call: int) -> np.ndarray:
    if not isinstance(result, dict) or "actions" not in result:
        got = sorted(result) if isinstance(result, dict) else type(result).__name__
        raise ValueError(f"policy.infer call {call}: expected a dict with key 'actions', got {got}")
    chunk = np.asarray(result["actions"], dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != action_dim:
        raise ValueError(f"policy.infer call {call}: 'actions' must have shape (k >= 1, {action_dim}), got {chunk.shape}")
    if not np.all(np.isfinite(chunk)):
        raise ValueError(f"policy.infer call {call}: 'actions' contains NaN or Inf")
    return chunk


def rollout(
    env: SimEnv,
    policy: Policy,
    seed: int,
    *,
    replan_interval: int = 1,
    record: bool = False,
    on_step: Callable[[SimEnv], None] | None = None,
) -> tuple[Trial, Recording | None]:
    """Run one episode of `env` under `policy`; `on_step(env)` is called after reset and every step."""
    if replan_interval < 1:
        raise ValueError(f"replan_interval must be >= 1, got {replan_interval}")
    obs = env.reset(seed)
    if hasattr(policy, "reset"):
        policy.reset(env.episode)
    rec = Recording() if record else None
    if on_step is not None:
        on_step(env)
    calls, steps, queue = 0, 0, []
    info: dict[str, Any] = {"success": False, "failure": None}
    done = False
    while not done:
        if not queue:
            chunk = _check_chunk(policy.infer({**obs, "prompt": env.episode.instruction}), env.action_dim, calls)
            calls += 1
            queue = list(chunk[: min(replan_interval, len(chunk))])
        action = queue.pop(0)
        result = env.step(action)
        if rec is not None:
            rec.observations.append(obs)
            rec.actions.append(np.asarray(action, dtype=np.float32))
            rec.rewards.append(result.reward)
            rec.terminated = result.terminated
        obs, info, steps = result.observation, result.info, steps + 1
        done = result.terminated or result.truncated
        if queue and not done and hasattr(policy, "observe"):
            policy.observe({**obs, "prompt": env.episode.instruction})
        if on_step is not None:
            on_step(env)
    failure = info["failure"] if info["failure"] is not None or info["success"] else "timeout"
    metrics = {k: v for k, v in info.items() if isinstance(v, float)}
    return Trial(int(seed), bool(info["success"]), steps, failure, calls, metrics), rec


class _VideoRecorder:
    """Collects the three cameras side by side; writes mp4 (imageio, if installed) or npz + a PNG strip."""

    def __init__(self, out_dir: pathlib.Path, fps: int):
        self.out_dir, self.fps = out_dir, fps
        self.frames: list[np.ndarray] = []

    def __call__(self, env: SimEnv) -> None:
        self.frames.append(np.concatenate([env.render(cam) for cam in CAMERAS], axis=1))

    def write(self, stem: str) -> pathlib.Path:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        frames = np.stack(self.frames)
        self.frames = []
        try:
            import imageio.v3 as iio  # optional: not a dependency of this project

            path = self.out_dir / f"{stem}.mp4"
            iio.imwrite(path, frames, fps=self.fps)
            return path
        except Exception:  # no imageio / no ffmpeg plugin: fall back to plain numpy + PNG
            import matplotlib.image

            path = self.out_dir / f"{stem}.npz"
            np.savez_compressed(path, frames=frames, fps=self.fps, cameras=np.array(CAMERAS))
            picks = np.unique(np.linspace(0, len(frames) - 1, 4).round().astype(int))
            matplotlib.image.imsave(self.out_dir / f"{stem}.png", np.concatenate(frames[picks], axis=0))
            return path


def evaluate(
    env: SimEnv,
    policy: Policy,
    *,
    episodes: int,
    seed: int = 0,
    replan_interval: int = 1,
    ensemble: EnsembleConfig | None = None,
    knockout: str | Iterable[str] = (),
    policy_name: str | None = None,
    video_dir: str | pathlib.Path | None = None,
    progress: Callable[[Trial], None] | None = None,
) -> EvalResult:
    """Evaluate `policy` on `episodes` trials (seeds seed, seed + 1, ...); optional video per trial;
    `ensemble`: temporal ensembling of its overlapping chunks, `knockout`: inputs stuck at their first-step
    values (module docstring)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    name = policy_name or getattr(policy, "name", type(policy).__name__)
    streams = parse_knockout(knockout)
    if streams:  # inside the ensemble: the policy's inputs change, its chunks are ensembled as without
        policy, name = KnockoutPolicy(policy, streams, CAMERAS), knockout_name(name, streams)
    if ensemble is not None:
        from psr_train.temporal_ensemble import EnsembledPolicy, ensembled_name

        policy, name = EnsembledPolicy(policy, ensemble), ensembled_name(name, ensemble)
    recorder = _VideoRecorder(pathlib.Path(video_dir), fps=30) if video_dir is not None else None
    trials = []
    for i in range(episodes):
        trial, _ = rollout(env, policy, seed + i, replan_interval=replan_interval, on_step=recorder)
        if recorder is not None:
            recorder.write(f"{env.task.name}_seed{trial.seed:05d}_{'success' if trial.success else 'failure'}")
        trials.append(trial)
        if progress is not None:
            progress(trial)
    return EvalResult(env.task.name, name, tuple(trials), streams)
