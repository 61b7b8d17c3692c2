"""A served PSR-VLA policy with openpi's interface: `infer(observation) -> {"actions": chunk}`.

The closed-loop evaluator (`psr_eval.sim.evaluate`) hands the policy raw robot observations; the policy
turns each into exactly the model input a training window holds, by the data pipeline's own functions
(`psr_jax.data.windowing`), so serving and training cannot drift apart:

    raw observation                          -> model input (batch of 1)
    ft, joint_state, joint_effort  (per step) -> normalized with the task's q01/q99, pushed into a ring
                                               buffer of the last h frames; the history (and its mask:
                                               frames before the episode start are masked, padded as
                                               the training windows pad them) is `sensor_window`'s
    cameras uint8[P, P, 3]                   -> `image_window`: resized with padding to the model
                                               resolution, mapped to [-1, 1]
    prompt + current normalized state        -> `tokenize` (pi0.5's "Task: ..., State: ...;" prompt)

then runs `PSRVLA.sample_actions` (jitted once; Z computed once per call, Sec. III-D) and maps the
normalized chunk float32[1, k, A] back to raw joint targets float32[k, J] (`unnormalize_actions`).

History between replans: with a replan interval r > 1 the evaluator asks for a chunk only every r steps;
it tells the policy every other observation through `observe(observation)`, so the ring buffer holds
consecutive 30 Hz frames as in training.

`model_inputs` / `training_targets` convert a loader batch (`psr_jax.data.schema`) into the model's
`Observation`, `SensorHistory` and Stage-1 targets; the training programs use the same functions.

Shape letters: B batch, h history, k action horizon, A model action dim, J robot joints.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from jaxtyping import Float

from openpi_bridge.observation import Observation
from psr_jax.data.loader import stack_windows
from psr_jax.data.normalization import TaskNormalizer
from psr_jax.data.schema import TARGET_KEYS
from psr_jax.data.windowing import EpisodeStreams, WindowConfig, image_window, sensor_window, tokenize
from psr_jax.psr_vla import PSRVLA, SensorHistory, validate_inputs

Params = dict[str, Any]
Tokenizer = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]
SampleFn = Callable[[Params, jax.Array, Observation, SensorHistory], jax.Array]
SENSOR_FIELDS: tuple[str, str, str] = ("ft", "joint_state", "joint_effort")


def model_inputs(batch: Mapping[str, Any]) -> tuple[Observation, SensorHistory]:
    """A batch of windows (schema keys, leading axis B) -> pi0.5's `Observation` and the sensor history."""
    missing = [k for k in ("images", "image_masks", "state", "tokenized_prompt", "tokenized_prompt_mask") if k not in batch]
    if missing:
        raise ValueError(f"batch lacks observation keys {missing} (build the loader with images and a tokenizer); "
                         f"has {sorted(batch)}")
    obs = Observation(
        images=dict(batch["images"]),
        image_masks=dict(batch["image_masks"]),
        state=batch["state"],
        tokenized_prompt=batch["tokenized_prompt"],
        tokenized_prompt_mask=batch["tokenized_prompt_mask"],
    )
    return obs, SensorHistory.from_batch(batch)


def training_targets(batch: Mapping[str, Any]) -> dict[str, Any]:
    """The Stage-1 targets of a batch (Eq. 2: future F/T, future effort, terminal displacement + masks)."""
    missing = [k for k in TARGET_KEYS if k not in batch]
    if missing:
        raise ValueError(f"batch lacks target keys {missing}; has {sorted(batch)}")
    return {k: batch[k] for k in TARGET_KEYS}


def make_sample_fn(model: PSRVLA, num_steps: int = 10) -> SampleFn:
    """`sample(params, rng, obs, sensors) -> float32[B, k, A]`, jitted (one compile per batch shape)."""

    def sample(params: Params, rng: jax.Array, obs: Observation, sensors: SensorHistory) -> jax.Array:
        return model.sample_actions(params, rng, obs, sensors, num_steps=num_steps)

    return jax.jit(sample)


def served_params(params: Params) -> Params:
    """The parameters a policy needs: everything but the training-only prediction decoder (Sec. III-D)."""
    return {k: v for k, v in params.items() if k != "psr_decoder"}


@dataclasses.dataclass
class _History:
    """The normalized, dimension-padded sensor frames of the current episode, newest last (at most h)."""

    frames: collections.deque
    prompt: str | None = None


class PSRPolicy:
    """PSR-VLA behind openpi's policy interface, for one task (whose norm stats it applies).

    Args:
      model, params: the PSR-VLA and its (Stage-2-trained) parameters; the decoder is dropped.
      normalizer: the dataset's per-task norm stats (the same object the loader normalized with).
      task: the task whose stats apply (an episode handed to `reset` overrides it).
      tokenizer: `(prompt, state) -> (tokens, mask)`, e.g. `PaligemmaTokenizer.tokenize`.
      window_config: the windows the model was trained on (h, A, effort padding, image size, padding).
      sample_fn: a `make_sample_fn(model, ...)` result to share its compiled program (e.g. with an
        offline evaluation at batch 1); default: a fresh one with `num_steps` flow steps.
      rng: the flow-matching noise of call n is drawn from `fold_in(rng, n)` (default `key(0)`); pass a key
        of the same implementation as the other callers of a shared `sample_fn`, or it compiles again.
    """

    def __init__(
        self,
        model: PSRVLA,
        params: Params,
        *,
        normalizer: TaskNormalizer,
        task: str,
        tokenizer: Tokenizer,
        window_config: WindowConfig,
        sample_fn: SampleFn | None = None,
        num_steps: int = 10,
        rng: jax.Array | None = None,
        name: str = "psr_vla",
    ):
        c = model.config.psr
        expected = {"history": c.history, "action_dim": c.action_dim, "effort_dim": c.effort_channels}
        for key, want in expected.items():
            if getattr(window_config, key) != want:
                raise ValueError(f"window_config.{key} is {getattr(window_config, key)}, the model needs {want}")
        if tuple(window_config.image_size) != tuple(model.config.pi05.image_resolution):
            raise ValueError(f"window_config.image_size {window_config.image_size} != the model's image resolution "
                             f"{model.config.pi05.image_resolution}")
        normalizer.task_stats(task)  # fails now, naming the task, if the stats lack it
        self.model, self.params = model, served_params(params)
        self.normalizer, self.task, self.tokenizer, self.window_config = normalizer, task, tokenizer, window_config
        self.name = name
        self._sample = sample_fn if sample_fn is not None else make_sample_fn(model, num_steps)
        self._rng = jax.random.key(0) if rng is None else rng
        self.calls = 0  # infer calls (the noise index)
        self.frames_seen = 0  # observations pushed into the history (infer and observe)
        self._history = _History(collections.deque(maxlen=window_config.history))

    # ------------------------------------------------------------------ episode and history

    def reset(self, episode: Any = None) -> None:
        """Start of an episode: empty history (its first frames will be masked as in training)."""
        if episode is not None and getattr(episode, "task", None):
            self.normalizer.task_stats(episode.task)
            self.task = episode.task
        self._history = _History(collections.deque(maxlen=self.window_config.history))

    def _frame(self, observation: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """One normalized frame, joint state padded to A and effort to C_eff (as `prepare_episode`)."""
        cfg = self.window_config
        frame = {}
        for field in SENSOR_FIELDS:
            if field not in observation:
                raise KeyError(f"observation lacks {field!r}; has {sorted(observation)}")
            x = np.asarray(observation[field], np.float32)
            if x.ndim != 1 or not np.all(np.isfinite(x)):
                raise ValueError(f"observation[{field!r}]: expected finite float[C], got shape {x.shape} "
                                 f"with {int(np.sum(~np.isfinite(x)))} non-finite values")
            frame[field] = self.normalizer.normalize(self.task, field, x)
        width = {"joint_state": cfg.action_dim, "joint_effort": cfg.effort_dim or frame["joint_effort"].shape[0]}
        for field, dim in width.items():
            if frame[field].shape[0] > dim:
                raise ValueError(f"observation[{field!r}] has {frame[field].shape[0]} channels, the model takes {dim}")
            frame[field] = np.pad(frame[field], (0, dim - frame[field].shape[0]))
        frame["num_joints"] = np.asarray(observation["joint_state"]).shape[0]
        return frame

    def observe(self, observation: Mapping[str, Any]) -> None:
        """Push one observation into the sensor history (the evaluator calls it between replans)."""
        self._history.frames.append(self._frame(observation))
        self.frames_seen += 1

    def history_window(self, prompt: str) -> dict[str, np.ndarray]:
        """The sensor part of a training window at the newest frame (history, masks, state), via
        `sensor_window` on the buffered frames, so masks and edge padding are the training windows'."""
        frames = list(self._history.frames)
        if not frames:
            raise RuntimeError("PSRPolicy: no observation in the history yet (call infer or observe first)")
        n, a, j = len(frames), self.window_config.action_dim, frames[-1]["num_joints"]
        streams = EpisodeStreams(
            name="live", task=self.task, language_instruction=prompt,
            ft=np.stack([f["ft"] for f in frames]),
            joint_state=np.stack([f["joint_state"] for f in frames]),
            joint_effort=np.stack([f["joint_effort"] for f in frames]),
            actions=np.zeros((n, a), np.float32),  # unknown at serving time; the window's action keys are unused
            joint_mask=np.arange(a) < j,
            action_mask=np.arange(a) < self.normalizer.task_stats(self.task)["actions"].num_channels,
        )
        # The buffer holds at most h frames, so at its newest frame the window's history is exactly the
        # buffer, and frames before the episode start (a buffer shorter than h) are masked.
        window = sensor_window(streams, n - 1, self.window_config)
        return window | tokenize(streams, window["state"], self.tokenizer)

    # ------------------------------------------------------------------ inference

    def model_batch(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """Pushes `observation` and returns the batch-of-1 window the model reads."""
        if "prompt" not in observation:
            raise KeyError(f"observation lacks 'prompt' (the language instruction); has {sorted(observation)}")
        self.observe(observation)
        window = self.history_window(str(observation["prompt"]))
        window |= image_window(observation, self.window_config)
        return stack_windows([window])

    def infer(self, observation: Mapping[str, Any]) -> dict[str, Float[np.ndarray, "k J"]]:
        batch = self.model_batch(observation)
        obs, sensors = model_inputs(batch)
        validate_inputs(self.model.config, obs, sensors)  # shapes, dtypes and finite values, before the call
        rng = jax.random.fold_in(self._rng, self.calls)
        self.calls += 1
        normalized = np.asarray(jax.device_get(self._sample(self.params, rng, obs, sensors)))[0]  # k A
        return {"actions": self.normalizer.unnormalize_actions(self.task, normalized)}
