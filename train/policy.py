"""A served policy (PSR-VLA or any Stage-2 method of `psr_jax.methods`) with openpi's interface: `infer(observation) -> {"actions": chunk}`.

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

then runs the model's `sample_actions` (jitted once; PSR-VLA's Z computed once per call, Sec. III-D; a
baseline's head once per call likewise) and maps the
normalized chunk float32[1, k, A] back to raw joint targets float32[k, J] (`unnormalize_actions`). A policy
trained on delta actions (`delta_action_mask`, openpi's convention, `psr_jax.data.delta_actions`) predicts
its masked channels relative to the joint state of the observation it was asked with; `finish` adds that
raw state back, so every caller (`psr serve`, `psr sim eval`, `psr eval actions`) gets absolute targets.
The inputs its task's channel config masks (`input_masks`, an idle arm's channels) are masked as in
training.

History between replans: with a replan interval r > 1 the evaluator asks for a chunk only every r steps;
it tells the policy every other observation through `observe(observation)`, so the ring buffer holds
consecutive 30 Hz frames as in training.

A window becomes the model's input by `psr_jax.model_inputs.model_inputs`, the conversion the training
programs and `psr eval` use.

A trained policy on disk (`save_policy` writes it, `load_policy` reads it back as a `PSRPolicy`,
`psr sim eval --policy DIR` evaluates it):

    DIR/policy.json                          {"format": "psr_vla_policy", "format_version": 1,
                                              "method": M, "config": method_to_dict(model)["config"],
                                              "task": T, "tasks": [T, ...] (every task's stats),
                                              "camera_image_size": [H, W] (the training data's cameras),
                                              "window_config": {WindowConfig fields}, "num_steps": flow steps,
                                              "tokenizer": {"max_len": L, "vocab_size": V},
                                              "rng": {"impl": ..., "key_data": [...]} | null,
                                              "delta_action_mask": [bool] * J_action,
                                              "action_space": "joint" | "tcp_delta",
                                              "input_channel_masks": {ft, joint_state,
                                                  joint_effort: [bool]} | null,
                                              "dtype": "float32" | "bfloat16"}
    DIR/params/                              openpi_bridge.checkpoint.save_params of the served parameters
                                              (no psr_decoder); the pi0.5 keys keep openpi's layout, so
                                              openpi's restore_params reads that part
    DIR/norm_stats/T/norm_stats.json         each task's openpi norm stats (openpi_bridge.norm_stats); T of
                                              "task" is the default, an episode's (or a request's) task picks
    DIR/tokenizer.model                      the SentencePiece model the prompts were tokenized with

The directory is assembled under a temporary sibling and renamed into place, so an interrupted save
leaves no half policy at DIR. `method` names the model (pi05, forcevla, forcevla2, psr_vla;
`psr_jax.methods.method_from_dict` rebuilds it); a policy.json without it (written before the baselines)
is PSR-VLA's, whose "config" is `psr_vla.config_to_dict`. `rng` is the key of the flow-matching noise (call n draws from
fold_in(rng, n)): with it an evaluation of the loaded policy repeats the saving run's draws exactly.
`delta_action_mask` (absent: all False, absolute targets; kept out of "window_config", whose field it
fills on load), `action_space` (absent: "joint") and `input_channel_masks` (absent: none) were added with
delta actions; a policy written before them loads as the absolute, every-channel policy it was.

`dtype` is the dtype of every floating-point parameter on disk (absent: float32, policies written before
it). `load_policy` runs a policy in its dtype: bfloat16 parameters with bfloat16 activations (the
config's `pi05.dtype` and `psr.dtype` replaced at load; the manifest keeps the trained config), float32
with the trained config's activation dtypes; its `dtype=` (`psr serve --dtype`) overrides.

On several processes (multi-host Stage 2), every process calls `save_policy` with the same global
`jax.Array`s: orbax writes each process's shards of params/, process 0 the small files and the rename.

Shape letters: B batch, h history, k action horizon, A model action dim, J robot joints.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import functools
import json
import os
import pathlib
import shutil
import uuid
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jaxtyping import Float

from openpi_bridge.checkpoint import CheckpointMismatchError, flatten_params, load_params, save_params
from openpi_bridge.errors import ConfigError, ExpectedError
from openpi_bridge.norm_stats import NormStats, load_norm_stats, save_norm_stats
from openpi_bridge.observation import Observation
from openpi_bridge.tokenizer import PaligemmaTokenizer
from psr_jax.data.delta_actions import (
    DEFAULT_ACTION_SPACE,
    check_action_space,
    is_delta,
    resolve_mask,
    to_absolute,
)
from psr_jax.data.loader import stack_windows
from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
from psr_jax.data.windowing import (
    INPUT_MASK_FIELDS,
    EpisodeStreams,
    WindowConfig,
    image_window,
    input_mask,
    sensor_window,
    tokenize,
)
from psr_jax.methods import DEFAULT_METHOD, SensorSpec, method_from_dict, method_to_dict
from psr_jax.methods.base import validate_method_inputs
from psr_jax.model_inputs import model_inputs
from psr_jax.psr_vla import PSRVLA, SensorHistory, validate_inputs

Params = dict[str, Any]
Tokenizer = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]
SampleFn = Callable[[Params, jax.Array, Observation, SensorHistory], jax.Array]
BatchSampleFn = Callable[[Params, list[jax.Array], Observation, SensorHistory], jax.Array]
SENSOR_FIELDS: tuple[str, str, str] = ("ft", "joint_state", "joint_effort")


# One jitted program per (model, num_steps), memoized: the models are frozen dataclasses, equal when their
# configs are, so every policy of one config loaded in a process (`psr reproduce` runs every step in
# one process: one method's `psr sim eval` on every task) shares one trace and one compile instead of
# re-tracing and re-lowering the whole sampler at every load.
@functools.lru_cache(maxsize=32)
def make_sample_fn(model: Any, num_steps: int = 10) -> SampleFn:
    """`sample(params, rng, obs, sensors) -> float32[B, k, A]`, jitted (one compile per batch shape)."""

    def sample(params: Params, rng: jax.Array, obs: Observation, sensors: SensorHistory) -> jax.Array:
        return model.sample_actions(params, rng, obs, sensors, num_steps=num_steps)

    return jax.jit(sample)


@functools.lru_cache(maxsize=32)
def make_batch_sample_fn(model: Any, num_steps: int = 10) -> BatchSampleFn:
    """`sample(params, keys, obs, sensors) -> float32[B, k, A]` for B = len(keys) requests stacked in one
    batch, jitted (one compile per B). Row b's flow noise is drawn from keys[b] exactly as a batch-of-1
    `make_sample_fn` call with that key draws it, so row b is the chunk of a lone call with keys[b]."""
    c = model.config.pi05

    def sample(params: Params, keys: list[jax.Array], obs: Observation, sensors: SensorHistory) -> jax.Array:
        noise = jnp.concatenate([jax.random.normal(key, (1, c.action_horizon, c.action_dim)) for key in keys])
        return model.sample_actions(params, keys[0], obs, sensors, num_steps=num_steps, noise=noise)

    return jax.jit(sample)


def method_name(model: Any) -> str:
    """The `psr_jax.methods` name of a model (PSR-VLA or a baseline)."""
    return "psr_vla" if isinstance(model, PSRVLA) else str(model.name)


def sensor_spec(model: Any) -> SensorSpec | None:
    """The sensor history the model reads (None: plain pi0.5 reads none)."""
    return SensorSpec.of(model.config.psr) if isinstance(model, PSRVLA) else model.config.sensors


def validate_model_inputs(model: Any, obs: Observation, sensors: SensorHistory) -> None:
    """The model's own input checks (shapes, dtypes, finite values) of a batch, for any method."""
    if isinstance(model, PSRVLA):
        validate_inputs(model.config, obs, sensors)
    else:
        validate_method_inputs(model.config.pi05, sensor_spec(model), obs, sensors)


def served_params(params: Params) -> Params:
    """The parameters a policy needs: everything but the training-only prediction decoder (Sec. III-D)."""
    return {k: v for k, v in params.items() if k != "psr_decoder"}


@dataclasses.dataclass
class _History:
    """The normalized, dimension-padded sensor frames of the current episode, newest last (at most h)."""

    frames: collections.deque
    prompt: str | None = None


class PSRPolicy:
    """A Stage-2 model behind openpi's policy interface, for one task (whose norm stats it applies).

    Args:
      model, params: the PSR-VLA (or a baseline of `psr_jax.methods`) and its Stage-2-trained parameters;
        PSR-VLA's decoder is dropped.
      normalizer: the dataset's per-task norm stats (the same object the loader normalized with).
      task: the task whose stats apply (an episode handed to `reset` overrides it).
      tokenizer: `(prompt, state) -> (tokens, mask)`, e.g. `PaligemmaTokenizer.tokenize`.
      window_config: the windows the model was trained on (h, A, effort padding, image size, padding).
      sample_fn: a `make_sample_fn(model, ...)` result to share its compiled program (e.g. with an
        offline evaluation at batch 1); default: a fresh one with `num_steps` flow steps.
      rng: the flow-matching noise of call n is drawn from `fold_in(rng, n)` (default `key(0)`); pass a key
        of the same implementation as the other callers of a shared `sample_fn`, or it compiles again.
      name: the policy's name in reports (default: the method's name).
      action_space: what its actions are ("joint" | "tcp_delta"), as the dataset it was trained on said.
      input_masks: the task's channel config, {ft | joint_state | joint_effort: bool[C]} (None: every channel).

    The delta mask is `window_config.delta_action_mask` (`.delta_action_mask`: bool[J_action]).
    """

    def __init__(
        self,
        model: Any,
        params: Params,
        *,
        normalizer: TaskNormalizer,
        task: str,
        tokenizer: Tokenizer,
        window_config: WindowConfig,
        sample_fn: SampleFn | None = None,
        num_steps: int = 10,
        rng: jax.Array | None = None,
        name: str | None = None,
        action_space: str = DEFAULT_ACTION_SPACE,
        input_masks: Mapping[str, Any] | None = None,
    ):
        spec = sensor_spec(model)
        expected = {"action_dim": model.config.pi05.action_dim}
        if spec is not None:  # the windows' sensor history must be the one the model reads
            expected |= {"history": spec.history, "action_dim": spec.action_dim, "effort_dim": spec.effort_channels}
        for key, want in expected.items():
            if getattr(window_config, key) != want:
                raise ConfigError(f"window_config.{key} is {getattr(window_config, key)}, the model needs {want}")
        if tuple(window_config.image_size) != tuple(model.config.pi05.image_resolution):
            raise ConfigError(f"window_config.image_size {window_config.image_size} != the model's image resolution "
                             f"{model.config.pi05.image_resolution}")
        normalizer.task_stats(task)  # fails now, naming the task, if the stats lack it
        self.action_space = check_action_space(action_space, where="policy action_space")
        self.input_masks = None if input_masks is None else {f: np.asarray(m, bool) for f, m in input_masks.items()}
        unknown = sorted(set(self.input_masks or {}) - set(INPUT_MASK_FIELDS))
        if unknown:
            raise ConfigError(f"input_masks: unknown streams {unknown}; expected some of {list(INPUT_MASK_FIELDS)}")
        a_raw = normalizer.task_stats(task)["actions"].num_channels
        try:
            self.delta_action_mask = resolve_mask(window_config.delta_action_mask, a_raw)
        except ValueError as e:
            raise ConfigError(f"window_config.{e}") from None
        self.model, self.params = model, served_params(params)
        self.normalizer, self.task, self.tokenizer, self.window_config = normalizer, task, tokenizer, window_config
        self.action_stats  # noqa: B018  (fails now, naming the key, if a delta policy lacks its delta stats)
        self.name = method_name(model) if name is None else name
        self._sample = sample_fn if sample_fn is not None else make_sample_fn(model, num_steps)
        self._batch_sample = make_batch_sample_fn(model, num_steps)  # `sample_batch` for B > 1
        self._rng = jax.random.key(0) if rng is None else rng
        self.calls = 0  # infer calls (the noise index)
        self.frames_seen = 0  # observations pushed into the history (infer and observe)
        self._history = _History(collections.deque(maxlen=window_config.history))

    @property
    def action_stats(self) -> NormStats:
        """The stats the model's actions are (un)normalized with (the delta stats on the delta channels)."""
        return self.normalizer.action_stats(self.task, self.delta_action_mask, self.window_config.action_horizon)

    # ------------------------------------------------------------------ episode and history

    def reset(self, episode: Any = None) -> None:
        """Start of an episode: empty history (its first frames will be masked as in training)."""
        if episode is not None and getattr(episode, "task", None):
            self.normalizer.task_stats(episode.task)
            self.task = episode.task
        self._history = _History(collections.deque(maxlen=self.window_config.history))

    def fork(self) -> PSRPolicy:
        """This policy with an empty history and its own call counter (noise index 0), sharing the model,
        parameters, stats, tokenizer and compiled programs: a server keeps one per connection."""
        twin = copy.copy(self)
        twin.calls = twin.frames_seen = 0
        twin._history = _History(collections.deque(maxlen=self.window_config.history))
        return twin

    @property
    def dtype(self) -> str:
        """The dtype of the floating-point parameters ("float32", "bfloat16"; several joined by "+")."""
        return "+".join(sorted({np.dtype(x.dtype).name for x in jax.tree.leaves(self.params)
                                if jnp.issubdtype(x.dtype, jnp.floating)}))

    @property
    def history_frames(self) -> int:
        """Frames in the sensor history now (at most h)."""
        return len(self._history.frames)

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
        frame["num_channels"] = {f: frame[f].shape[0] for f in ("ft", "joint_effort")}  # real ones: the masks
        width = {"joint_state": cfg.action_dim, "joint_effort": cfg.effort_dim or frame["joint_effort"].shape[0],
                 "ft": cfg.ft_dim or frame["ft"].shape[0]}
        for field, dim in width.items():
            if frame[field].shape[0] > dim:
                raise ValueError(f"observation[{field!r}] has {frame[field].shape[0]} channels, the model takes {dim}")
            frame[field] = np.pad(frame[field], (0, dim - frame[field].shape[0]))
        frame["num_joints"] = np.asarray(observation["joint_state"]).shape[0]
        frame["raw_joint_state"] = np.asarray(observation["joint_state"], np.float32)  # delta actions' origin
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
            joint_mask=input_mask(self.input_masks, "joint_state", j, a),
            action_mask=np.arange(a) < self.normalizer.task_stats(self.task)["actions"].num_channels,
            ft_mask=input_mask(self.input_masks, "ft", frames[-1]["num_channels"]["ft"], frames[-1]["ft"].shape[0]),
            effort_mask=input_mask(self.input_masks, "joint_effort", frames[-1]["num_channels"]["joint_effort"],
                                   frames[-1]["joint_effort"].shape[0]),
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

    def prepare(self, observation: Mapping[str, Any]) -> tuple[dict[str, Any], jax.Array]:
        """`infer` up to the model call: pushes `observation`, builds and checks the batch-of-1 model
        input, and takes this call's noise key (call n draws from fold_in(rng, n))."""
        batch = self.model_batch(observation)
        obs, sensors = model_inputs(batch)
        validate_model_inputs(self.model, obs, sensors)  # shapes, dtypes and finite values, before the call
        rng = jax.random.fold_in(self._rng, self.calls)
        self.calls += 1
        return batch, rng

    def sample_batch(self, batches: list[Mapping[str, Any]], keys: list[jax.Array]) -> Float[np.ndarray, "B k A"]:
        """The model call for B prepared requests (`prepare` results, of this policy or its forks) in one
        batch: normalized chunks float32[B, k, A]. B = 1 runs `infer`'s own program; B > 1 draws row b's
        noise from keys[b] as B = 1 does (`make_batch_sample_fn`)."""
        if len(batches) != len(keys) or not batches:
            raise ValueError(f"sample_batch: {len(batches)} batches and {len(keys)} keys (need the same, >= 1)")
        if len(batches) == 1:
            obs, sensors = model_inputs(batches[0])
            return np.asarray(jax.device_get(self._sample(self.params, keys[0], obs, sensors)), np.float32)
        obs, sensors = model_inputs(jax.tree.map(lambda *xs: np.concatenate(xs), *batches))
        return np.asarray(jax.device_get(self._batch_sample(self.params, list(keys), obs, sensors)), np.float32)

    def current_joint_state(self) -> Float[np.ndarray, " J"]:
        """The raw joint state of the newest observation (the state a chunk asked for now starts from)."""
        if not self._history.frames:
            raise RuntimeError("PSRPolicy: no observation in the history yet (call infer or observe first)")
        return self._history.frames[-1]["raw_joint_state"]

    def to_raw(self, normalized: Float[np.ndarray, "... k A"],
               state: Float[np.ndarray, "... J"] | None = None) -> Float[np.ndarray, "... k J_action"]:
        """Normalized chunks -> absolute raw targets: unnormalized with the policy's action stats, then, on
        the delta channels, the raw joint state the chunk starts from added (`state`: default the newest
        observation's)."""
        raw = np.asarray(self.normalizer.unnormalize_actions(self.task, normalized, delta_mask=self.delta_action_mask,
                                                             horizon=self.window_config.action_horizon))
        if not is_delta(self.delta_action_mask):
            return raw
        s = self.current_joint_state() if state is None else np.asarray(state)
        return to_absolute(raw, s, self.delta_action_mask).astype(np.float32)

    def finish(self, normalized: Float[np.ndarray, "k A"]) -> dict[str, Float[np.ndarray, "k J"]]:
        """One normalized chunk back to raw absolute joint targets: `infer`'s reply."""
        return {"actions": self.to_raw(normalized)}

    def infer(self, observation: Mapping[str, Any]) -> dict[str, Float[np.ndarray, "k J"]]:
        batch, rng = self.prepare(observation)
        return self.finish(self.sample_batch([batch], [rng])[0])  # k A


# -------------------------------------------------------------------------------------------------
# A policy directory (layout in the module docstring)

POLICY_FORMAT = "psr_vla_policy"
POLICY_FORMAT_VERSION = 1
POLICY_FILE = "policy.json"
PARAMS_DIR = "params"
NORM_STATS_DIR = "norm_stats"
TOKENIZER_FILE = "tokenizer.model"
_MANIFEST_KEYS = ("format", "format_version", "config", "task", "window_config", "num_steps", "tokenizer", "rng")
# Absent in older policies: "method" (before the baselines: psr_vla), "tasks" (one task: [task]),
# "camera_image_size" (unknown: `psr sim eval` renders at its default), and, before delta actions,
# "delta_action_mask", "action_space", "input_channel_masks" (absolute, "joint", every input).
_OPTIONAL_MANIFEST_KEYS = ("method", "tasks", "camera_image_size", "dtype",  # "dtype": absent = float32
                           "delta_action_mask", "action_space", "input_channel_masks")
POLICY_DTYPES = ("float32", "bfloat16")


class PolicyFormatError(ExpectedError, ValueError):
    """A policy directory whose policy.json is unreadable or not this format."""


def _policy_dtype(dtype: Any, where: str) -> np.dtype:
    name = np.dtype(dtype).name if not isinstance(dtype, str) else dtype
    if name not in POLICY_DTYPES:
        raise ConfigError(f"{where}: policy dtype {name!r} is not one of {list(POLICY_DTYPES)}")
    return np.dtype(jnp.dtype(name))


def cast_floats(tree: Any, dtype: Any) -> Any:
    """Every floating-point leaf of `tree` (arrays or ShapeDtypeStructs) in `dtype`; other leaves as they are.
    A sharded `jax.Array` stays sharded (each process casts its shards)."""
    dtype = jnp.dtype(dtype)

    def cast(x: Any) -> Any:
        if not jnp.issubdtype(x.dtype, jnp.floating) or x.dtype == dtype:
            return x
        if isinstance(x, jax.ShapeDtypeStruct):
            return jax.ShapeDtypeStruct(x.shape, dtype, sharding=x.sharding)
        return x.astype(dtype)

    return jax.tree.map(cast, tree)


def _served_abstract(model: Any, dtype: Any = None) -> Params:
    abstract = served_params(model.abstract_params())
    return abstract if dtype is None else cast_floats(abstract, dtype)


def _check_params(where: str, params: Params, model: Any, dtype: Any = None) -> None:
    """The served tree must be exactly the model's (minus the decoder, floating leaves in `dtype` if
    given): every offending path at once."""
    want = {p: (tuple(x.shape), np.dtype(x.dtype)) for p, x in flatten_params(_served_abstract(model, dtype)).items()}
    got = {p: (tuple(np.shape(x)), np.dtype(x.dtype)) for p, x in flatten_params(params).items()}
    mismatched = [(p, f"{want[p][0]} {want[p][1].name}", f"{got[p][0]} {got[p][1].name}")
                  for p in sorted(set(want) & set(got)) if want[p] != got[p]]
    missing, unexpected = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(where, missing=missing, unexpected=unexpected, mismatched=mismatched)


def _task_stats(norm_stats_dir_or_stats: Any) -> dict[str, NormStats]:
    if isinstance(norm_stats_dir_or_stats, Mapping):
        stats = dict(norm_stats_dir_or_stats)
    else:
        stats = load_norm_stats(norm_stats_dir_or_stats)  # a directory holding norm_stats.json, or the file
    missing = [k for k in NORM_KEYS.values() if k not in stats]
    if missing:
        raise ConfigError(f"norm stats lack keys {missing} (the policy normalizes {sorted(NORM_KEYS.values())}); "
                         f"have {sorted(stats)}")
    for key in NORM_KEYS.values():
        if not isinstance(stats[key], NormStats) or not stats[key].has_quantiles:
            raise ConfigError(f"norm stats {key!r}: expected NormStats with q01/q99, got {stats[key]!r}")
    return stats


def _key_to_json(rng: jax.Array | None) -> dict[str, Any] | None:
    if rng is None:
        return None
    return {"impl": str(jax.random.key_impl(rng)), "key_data": np.asarray(jax.random.key_data(rng)).tolist()}


def _key_from_json(d: Mapping[str, Any] | None) -> jax.Array | None:
    if d is None:
        return None
    return jax.random.wrap_key_data(np.asarray(d["key_data"], np.uint32), impl=str(d["impl"]))


def _window_config_to_json(cfg: WindowConfig) -> dict[str, Any]:
    """The window config without `delta_action_mask` (policy.json keeps that at the top level)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()
            if k != "delta_action_mask"}


def _window_config_from_json(d: Mapping[str, Any], where: str) -> WindowConfig:
    known = {f.name for f in dataclasses.fields(WindowConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise PolicyFormatError(f"{where}: window_config has unknown keys {unknown}; WindowConfig has {sorted(known)}")
    fields = dict(d)
    for name in ("image_size", "cameras"):  # JSON lists back to the declared tuples
        if name in fields:
            fields[name] = tuple(fields[name])
    return WindowConfig(**fields)


def save_policy(
    directory: str | os.PathLike,
    *,
    model: Any,
    params: Params,
    task: str,
    norm_stats_dir_or_stats: str | os.PathLike | Mapping[str, NormStats],
    tokenizer_model_path: str | os.PathLike,
    window_config: WindowConfig,
    num_steps: int,
    rng: jax.Array | None = None,
    overwrite: bool = False,
    action_space: str = DEFAULT_ACTION_SPACE,
    input_masks: Mapping[str, Any] | None = None,
    norm_stats_by_task: Mapping[str, str | os.PathLike | Mapping[str, NormStats]] | None = None,
    camera_image_size: tuple[int, int] | None = None,
    dtype: str = "float32",
) -> pathlib.Path:
    """Write a trained policy to `directory` (layout in the module docstring); returns its absolute path.

    `params` may hold the prediction decoder (it is dropped); the rest must be exactly the model's tree
    (numpy or jax arrays; on several processes global `jax.Array`s, and every process calls this). Its
    floating-point leaves are stored in `dtype` (float32 or bfloat16: `policy.dtype` of a training run).
    `norm_stats_dir_or_stats` is the task's stats: a directory holding openpi's norm_stats.json (e.g. a
    dataset's `norm_stats/<task>`), the file, or the {key: NormStats} mapping. Everything is checked
    (as `PSRPolicy` checks it) before anything is written. `norm_stats_by_task` adds the other tasks of a
    multi-task dataset (each in the same forms; `task`'s own entry, if any, must be the same stats), so the
    policy normalizes each episode or request with its own task's stats. `camera_image_size` is the
    (H, W) of the training data's camera images, which `psr sim eval` renders at by default.
    """
    root = pathlib.Path(directory).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"save_policy: {root} already exists; pass overwrite=True to replace it")
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"save_policy: num_steps must be a positive int, got {num_steps!r}")
    dtype_name = np.dtype(_policy_dtype(dtype, f"save_policy {root}")).name
    served = cast_floats(served_params(params), dtype_name)
    _check_params(f"save_policy params for {root}", served, model, dtype_name)
    stats = _task_stats(norm_stats_dir_or_stats)
    all_stats = {task: stats}
    for other, given in (norm_stats_by_task or {}).items():
        if other != task:
            all_stats[other] = _task_stats(given)
    tokenizer = PaligemmaTokenizer(tokenizer_model_path, max_len=model.config.pi05.max_token_len)
    if tokenizer.vocab_size > model.config.pi05.vocab_size:
        raise ValueError(f"save_policy: tokenizer {tokenizer.model_path} has {tokenizer.vocab_size} pieces, the model "
                         f"embeds {model.config.pi05.vocab_size}")
    # The serving checks (window vs model sizes, stats for the task), without compiling anything.
    checked = PSRPolicy(model, served, normalizer=TaskNormalizer(all_stats), task=task,
                        tokenizer=tokenizer.tokenize, window_config=window_config, action_space=action_space,
                        input_masks=input_masks)
    described = method_to_dict(model)
    manifest = {
        "format": POLICY_FORMAT, "format_version": POLICY_FORMAT_VERSION, "method": described["method"],
        "config": described["config"],
        "task": task, "window_config": _window_config_to_json(window_config), "num_steps": num_steps,
        "tokenizer": {"max_len": tokenizer.max_len, "vocab_size": tokenizer.vocab_size}, "rng": _key_to_json(rng),
        "delta_action_mask": checked.delta_action_mask.tolist(), "action_space": checked.action_space,
        "input_channel_masks": None if checked.input_masks is None
        else {f: m.tolist() for f, m in checked.input_masks.items()},
        "tasks": sorted(all_stats),
        "dtype": dtype_name,
    }
    if camera_image_size is not None:
        manifest["camera_image_size"] = [int(x) for x in camera_image_size]
    main, many = jax.process_index() == 0, jax.process_count() > 1
    tmp = root.with_name(f".{root.name}.tmp-{_shared_token()}")  # one name on every process
    if main:
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    if many:
        multihost_utils.sync_global_devices(f"psr-save-policy-start-{tmp.name}")
    try:
        save_params(tmp / PARAMS_DIR, served)  # every process: its shards (orbax coordinates the rest)
        if main:
            for name, task_stats in all_stats.items():
                save_norm_stats(tmp / NORM_STATS_DIR / name, task_stats)
            shutil.copyfile(tokenizer.model_path, tmp / TOKENIZER_FILE)
            (tmp / POLICY_FILE).write_text(json.dumps(manifest, indent=2) + "\n")  # last: its presence means complete
            if root.exists():
                old = root.with_name(f".{root.name}.old-{uuid.uuid4().hex[:12]}")
                os.replace(root, old)
                os.replace(tmp, root)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, root)
    except BaseException:
        if main:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    if many:  # no process returns before the policy is in place
        multihost_utils.sync_global_devices(f"psr-save-policy-done-{tmp.name}")
    return root


def _shared_token() -> str:
    """A random hex token, process 0's on every process (the temporary directory all of them write into)."""
    token = np.frombuffer(uuid.uuid4().bytes[:8], np.uint32)
    if jax.process_count() > 1:
        token = np.asarray(multihost_utils.broadcast_one_to_all(token))
    return "".join(f"{int(v):08x}" for v in token)[:12]


def read_policy_manifest(directory: str | os.PathLike) -> dict[str, Any]:
    """The parsed, checked policy.json of a policy directory (no arrays read, nothing compiled).

    Raises FileNotFoundError (naming the path) for a missing directory or policy.json, and
    PolicyFormatError for a policy.json that is not this format."""
    root = pathlib.Path(directory).expanduser()
    if not root.is_dir():
        what = "is not a directory" if root.exists() else "does not exist"
        raise FileNotFoundError(f"policy directory {root} {what}")
    file = root / POLICY_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{root} is not a policy directory: {file} is missing (psr demo and "
                                "psr_train.policy.save_policy write one)")
    try:
        manifest = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PolicyFormatError(f"{file}: not valid JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != POLICY_FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise PolicyFormatError(f"{file}: expected format {POLICY_FORMAT!r}, found {found!r}")
    if manifest.get("format_version") != POLICY_FORMAT_VERSION:
        raise PolicyFormatError(f"{file}: format_version {manifest.get('format_version')!r}, this reader knows "
                                f"{POLICY_FORMAT_VERSION}")
    missing = sorted(set(_MANIFEST_KEYS) - set(manifest))
    unknown = sorted(set(manifest) - set(_MANIFEST_KEYS) - set(_OPTIONAL_MANIFEST_KEYS))
    if missing or unknown:
        raise PolicyFormatError(f"{file}: missing keys {missing}, unknown keys {unknown}; expected {list(_MANIFEST_KEYS)}")
    return manifest


def policy_tasks(manifest: Mapping[str, Any]) -> list[str]:
    """The tasks whose norm stats a policy holds (policy.json's "tasks"; older ones: its one "task")."""
    return list(manifest.get("tasks") or [manifest["task"]])


def run_config(config: Mapping[str, Any], dtype: str) -> dict[str, Any]:
    """A manifest's model config (JSON form) as a policy of `dtype` runs it: bfloat16 parameters compute
    in bfloat16 (pi0.5's and the PSR encoder's activation dtypes; float32 activations would only upcast
    every weight at every use); float32 keeps the trained activation dtypes. Norms, softmaxes, the router
    and the flow integration stay float32 as the modules define them."""
    out = copy.deepcopy(dict(config))
    if dtype == "bfloat16":
        for part in ("pi05", "psr"):
            if isinstance(out.get(part), dict) and "dtype" in out[part]:
                out[part]["dtype"] = "bfloat16"
    return out


def load_policy(
    directory: str | os.PathLike,
    *,
    num_steps: int | None = None,
    rng: jax.Array | None = None,
    sample_fn: SampleFn | None = None,
    name: str | None = None,
    remat: bool = False,
    dtype: str | None = None,
) -> PSRPolicy:
    """A `PSRPolicy` from a `save_policy` directory. The keywords override what the directory holds
    (`num_steps`, `rng`: the saved flow steps and noise key; `dtype`: the policy's dtype, float32 or
    bfloat16, see the module docstring) or pass through to `PSRPolicy`.

    The model is the manifest's method (`method_from_dict`; psr_vla when policy.json names none). The
    parameters are checked against its `abstract_params()` (PSR-VLA's minus the decoder) before any array
    is read (`openpi_bridge.checkpoint.load_params`: every missing / unexpected / mis-shaped path)."""
    manifest = read_policy_manifest(directory)
    root = pathlib.Path(directory).expanduser()
    where = str(root / POLICY_FILE)
    dtype_name = np.dtype(_policy_dtype(manifest.get("dtype", "float32") if dtype is None else dtype,
                                        where if dtype is None else "load_policy dtype")).name
    try:
        model = method_from_dict({"method": manifest.get("method", DEFAULT_METHOD),
                                  "config": run_config(manifest["config"], dtype_name)}, remat=remat)
    except (TypeError, ValueError, KeyError) as e:
        raise PolicyFormatError(f"{where}: {e}") from e
    window_config = _window_config_from_json(manifest["window_config"], where)
    window_config = window_config.replace(delta_action_mask=tuple(manifest.get("delta_action_mask") or ()))
    tasks = policy_tasks(manifest)
    for path in (root / PARAMS_DIR, *(root / NORM_STATS_DIR / t for t in tasks), root / TOKENIZER_FILE):
        if not path.exists():
            raise FileNotFoundError(f"policy directory {root} is incomplete: {path} is missing")
    params = load_params(root / PARAMS_DIR, _served_abstract(model, dtype_name), dtype=dtype_name)
    stats = {t: load_norm_stats(root / NORM_STATS_DIR / t) for t in tasks}
    tokenizer = PaligemmaTokenizer(root / TOKENIZER_FILE, max_len=int(manifest["tokenizer"]["max_len"]))
    return PSRPolicy(
        model, params, normalizer=TaskNormalizer(stats), task=manifest["task"],
        tokenizer=tokenizer.tokenize, window_config=window_config, sample_fn=sample_fn,
        num_steps=int(manifest["num_steps"]) if num_steps is None else num_steps,
        rng=_key_from_json(manifest["rng"]) if rng is None else rng, name=name,
        action_space=manifest.get("action_space", DEFAULT_ACTION_SPACE), input_masks=manifest.get("input_channel_masks"),
    )
