"""`psr demo`: the whole PSR-VLA pipeline end to end on a CPU, in minutes, on data it generates itself.

    psr demo [--out DIR] [--steps-stage1 N] [--steps-stage2 N] [--episodes N] [--preset default|smoke] ...

Stages (each prints real numbers; all of them land in DIR/summary.json):

  1 data      force-aware expert demonstrations of `plug_insertion` in the MuJoCo suite (small cameras)
              -> an RLDS dataset with a train / held-out split and per-task norm stats (DIR/dataset)
  2 pi0.5     the openpi pi0.5 checkpoint embedded in the repo (tests/fixtures/openpi_pi05_tiny_a:
              action horizon 10, action dim 32, 224 px, vocabulary 1024); a SentencePiece tokenizer
              trained on the task's pi0.5 prompts (no PaliGemma tokenizer can be downloaded here);
              actions sampled from pi0.5 alone
  3 PSR-VLA   the tiny PSR preset fitted to that pi0.5 and to the dataset's channels; parameter counts
              per part; identity at init (PSR-VLA samples what pi0.5 alone samples, contract 2)
  4 Stage 1   encoder + decoder trained, pi0.5 frozen (Eq. (1)); held-out MSE per target vs the
              persistence baseline (normalized space), before and after training
  5 Stage 2   all but the decoder trained (flow matching through the injected expert, Eq. (3));
              held-out action MSE / L1 in normalized space over the action-mask dims (paper Table II's
              metric), before (= pi0.5, injections still zero) and after, and a zero-action reference
  6 closed loop  the trained policy (`psr_train.policy.PSRPolicy`) in the simulator with a replan
              interval; success rate with its 95% Wilson interval (and the scripted expert on the same
              seeds for reference). After tens of steps the learned policy fails: that is reported as is.

After Stage 2 the trained policy is saved to DIR/policy (`psr_train.policy.save_policy`, with the noise key
the closed loop uses); the summary records the `psr sim eval ... --policy DIR/policy` command that repeats
the closed-loop trials of stage 6 from disk.

Compiled programs (fixed batch shapes, each compiled once): PSR init, pi0.5 sample (B=1), Stage-1 step,
Stage-1 evaluation, PSR-VLA sample (B=1, shared by the identity check, the held-out action metrics and the
closed-loop policy), Stage-2 step. XLA compiles dominate on a CPU: the persistent compilation cache
(default `~/.cache/psr-jax/xla`, `--no-compile-cache` to disable) makes a second run much faster.
Per stage the summary records wall time, the compile count and seconds (jax.monitoring events) and the
host load average, since other work on the machine changes every timing.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import json
import math
import os
import pathlib
import platform
import shlex
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

import numpy as np

from openpi_bridge.errors import ConfigError

_REPO = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_FIXTURE = _REPO / "tests" / "fixtures" / "openpi_pi05_tiny_a"
DEFAULT_OUT = "runs/demo"
_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Everything the demo does, sized for a 2-core CPU; `smoke` shrinks it for tests."""

    task: str = "plug_insertion"
    episodes: int = 8  # expert demonstrations generated
    heldout_fraction: float = 0.25  # per task, by whole episodes (8 -> 2 held out)
    image_size: int = 64  # camera pixels in the dataset (resized with padding to the model's 224)
    data_seed: int = 0  # demonstration i uses seed data_seed + i
    history: int = 12  # h (paper: 12 frames = 0.4 s at 30 Hz); k = p = the checkpoint's action horizon
    batch_size: int = 4
    steps_stage1: int = 40
    steps_stage2: int = 20
    lr_stage1: float = 1e-3  # our choice for a from-scratch tiny encoder (paper: 2e-5 at 1.17 B)
    lr_stage2: float = 3e-4  # our choice; the fixture's pi0.5 is a random init, not a trained policy
    warmup_steps: int = 5
    heldout_batches: int = 6  # Stage-1 held-out windows = heldout_batches * batch_size
    heldout_action_windows: int = 12  # held-out windows for the action metrics (batch 1 each)
    flow_steps: int = 10  # Euler steps of sample_actions (openpi's default)
    tokenizer_vocab: int = 1024  # at most the checkpoint's embedding rows
    eval_episodes: int = 2
    replan_interval: int = 5
    eval_seed: int = 1000  # closed-loop episode i uses eval_seed + i (not a training seed)
    eval_max_steps: int | None = None  # None: the task's own limit
    reference_expert: bool = True  # also evaluate the scripted expert on the same seeds
    seed: int = 0  # parameters, shuffling and flow-matching noise

    def __post_init__(self) -> None:
        for name in ("episodes", "image_size", "history", "batch_size", "steps_stage1", "steps_stage2",
                     "heldout_batches", "heldout_action_windows", "flow_steps", "eval_episodes", "replan_interval"):
            if getattr(self, name) < 1:
                raise ConfigError(f"DemoConfig.{name} must be >= 1, got {getattr(self, name)}")
        held = int(np.floor(self.episodes * self.heldout_fraction + 0.5))
        if not 1 <= held < self.episodes:
            raise ConfigError(f"DemoConfig: heldout_fraction {self.heldout_fraction} of {self.episodes} episodes holds "
                             f"out {held}; need at least 1 held-out and 1 training episode")
        if self.heldout_action_windows > self.heldout_batches * self.batch_size:
            raise ConfigError(f"DemoConfig.heldout_action_windows ({self.heldout_action_windows}) exceeds the held-out "
                             f"windows read ({self.heldout_batches} x {self.batch_size})")

    def replace(self, **changes: Any) -> DemoConfig:
        return dataclasses.replace(self, **changes)


PRESETS: Mapping[str, Callable[[], DemoConfig]] = {
    "default": DemoConfig,
    # A minute-scale run for tests: every stage runs, with a few steps each.
    "smoke": lambda: DemoConfig(episodes=4, heldout_fraction=0.25, history=4, steps_stage1=3, steps_stage2=2,
                                heldout_batches=2, heldout_action_windows=2, eval_episodes=1, eval_max_steps=15,
                                reference_expert=False),
}


def demo_preset(name: str, **overrides: Any) -> DemoConfig:
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"demo preset {name!r} not found; available: {sorted(PRESETS)}.{hint}")
    return PRESETS[name]().replace(**overrides)


# -------------------------------------------------------------------------------------------------
# Bookkeeping: per-stage wall time, XLA compiles and host load


@dataclasses.dataclass
class StageRecord:
    name: str
    wall_s: float = 0.0
    compiles: int = 0
    compile_s: float = 0.0
    cache_hits: int = 0
    load_avg_1m: tuple[float, float] = (math.nan, math.nan)  # at start, at end

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class _CompileMeter:
    """Counts XLA backend compiles (and persistent-cache hits) while active (jax.monitoring listeners)."""

    def __init__(self) -> None:
        self.compiles, self.compile_s, self.cache_hits = 0, 0.0, 0

    def _on_duration(self, event: str, duration: float, **_: Any) -> None:
        if event == _COMPILE_EVENT:
            self.compiles += 1
            self.compile_s += duration

    def _on_event(self, event: str, **_: Any) -> None:
        if event == _CACHE_HIT_EVENT:
            self.cache_hits += 1

    @contextlib.contextmanager
    def active(self) -> Iterator[_CompileMeter]:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(self._on_duration)
        jax.monitoring.register_event_listener(self._on_event)
        try:
            yield self
        finally:
            jax.monitoring.unregister_event_duration_listener(self._on_duration)
            jax.monitoring.unregister_event_listener(self._on_event)


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return math.nan


@contextlib.contextmanager
def _stage(records: list[StageRecord], name: str, title: str, log: Callable[[str], None]) -> Iterator[StageRecord]:
    rec = StageRecord(name)
    log(f"\n[{len(records) + 1}] {title}   (load average {_load():.2f})")
    start, load0 = time.perf_counter(), _load()
    meter = _CompileMeter()
    with meter.active():
        yield rec
    rec.wall_s = time.perf_counter() - start
    rec.compiles, rec.compile_s, rec.cache_hits = meter.compiles, meter.compile_s, meter.cache_hits
    rec.load_avg_1m = (load0, _load())
    records.append(rec)
    log(f"    -> {rec.wall_s:.1f} s wall, {rec.compiles} XLA compiles ({rec.compile_s:.1f} s), "
        f"{rec.cache_hits} compilation-cache hits")


def _timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


# -------------------------------------------------------------------------------------------------
# Pieces (each usable on its own; the tests call them)


def train_tokenizer(sentences: list[str], out_prefix: pathlib.Path, vocab_size: int) -> pathlib.Path:
    """A small SentencePiece model trained on `sentences` (`vocab_size` is an upper bound, so every id
    fits an embedding table of `vocab_size` rows); returns the .model path."""
    from openpi_bridge.tokenizer import train_sentencepiece

    return train_sentencepiece(sentences, out_prefix, vocab_size, hard_vocab_limit=False)


def prompt_sentences(episodes: Iterable[Any], normalizer: Any) -> list[str]:
    """pi0.5 prompt strings ("Task: ..., State: ...;\\nAction: ") of every step of `episodes`, plus the
    bare instructions: the text the tokenizer will see."""
    from openpi_bridge.tokenizer import format_prompt

    sentences, instructions = [], set()
    for ep in episodes:
        states = normalizer.normalize(ep.task, "joint_state", ep.joint_state)
        instructions.add(ep.language_instruction)
        sentences.extend(format_prompt(ep.language_instruction, s) for s in states)
    return sorted(instructions) + sentences


def count_params(tree: Any) -> int:
    import jax

    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def slice_batch(batch: Mapping[str, Any], i: int) -> dict[str, Any]:
    """Example i of a batch as a batch of 1."""
    import jax

    return jax.tree.map(lambda x: x[i:i + 1], dict(batch))


def action_errors(pred: np.ndarray, batch: Mapping[str, Any]) -> dict[str, float]:
    """Sums of squared / absolute errors and the element count over the valid action entries: dims of the
    action mask, steps inside the episode (paper Table II's metric, normalized space)."""
    target = np.asarray(batch["actions"], np.float64)
    mask = np.asarray(batch["action_mask"])[:, None, :] & np.asarray(batch["action_pad_mask"])[:, :, None]
    err = np.where(mask, np.asarray(pred, np.float64) - target, 0.0)
    return {"se": float(np.sum(err**2)), "ae": float(np.sum(np.abs(err))), "count": float(mask.sum())}


def _finish(acc: dict[str, float]) -> dict[str, float]:
    n = max(acc["count"], 1.0)
    return {"mse": acc["se"] / n, "l1": acc["ae"] / n, "count": acc["count"]}


def _add(acc: dict[str, float], x: Mapping[str, float]) -> None:
    for k, v in x.items():
        acc[k] = acc.get(k, 0.0) + v


def make_loss_fns(model: Any) -> tuple[Callable, Callable]:
    """(stage1_loss_fn, stage2_loss_fn) in `psr_train.loop`'s form `(params, rng, batch) -> (loss, metrics)`."""
    import jax.numpy as jnp
    from psr_train.policy import model_inputs, training_targets

    def stage1(params, rng, batch):
        obs, sensors = model_inputs(batch)  # train=True: openpi's image augmentation, the config's dropout
        return model.stage1_loss(params, obs, sensors, training_targets(batch), rng=rng, train=True)

    def stage2(params, rng, batch):
        obs, sensors = model_inputs(batch)
        loss = jnp.mean(model.stage2_loss(params, rng, obs, sensors, batch["actions"], train=True))
        return loss, {"flow_mse": loss}

    return stage1, stage2


def make_stage1_eval(model: Any) -> Callable:
    """Jitted `(params, batch) -> {target: (sse_model, sse_persistence, count)}` on one batch."""
    import jax
    from psr_train.policy import model_inputs, training_targets

    from psr_jax.losses import persistence_baseline, prediction_sse

    c = model.config.psr

    def evaluate(params, batch):
        obs, sensors = model_inputs(batch)
        targets = training_targets(batch)
        _, metrics = model.stage1_loss(params, obs, sensors, targets)
        base = persistence_baseline(batch["ft_history"], batch["joint_effort_history"], batch["history_mask"],
                                    c.horizon, targets["displacement_zero"])
        # Same masks for both, so the baseline's counts are the model's: its SSE is MSE x count.
        return {k: (metrics[f"mse/{k}"] * n, sse, n) for k, (sse, n) in prediction_sse(base, targets).items()}

    return jax.jit(evaluate)


def stage1_heldout(eval_fn: Callable, params: Any, batches: list[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Held-out MSE per target for the model and the persistence baseline, summed over batches."""
    import jax

    acc: dict[str, list[float]] = {}
    for batch in batches:
        for k, vals in jax.device_get(eval_fn(params, batch)).items():
            acc[k] = [a + float(v) for a, v in zip(acc.get(k, [0.0, 0.0, 0.0]), vals, strict=True)]
    out = {}
    for k, (sse_m, sse_p, n) in acc.items():
        n = max(n, 1.0)
        out[k] = {"mse": sse_m / n, "persistence_mse": sse_p / n, "ratio": (sse_m / sse_p) if sse_p > 0 else math.nan,
                  "count": n}
    return out


def action_metrics(sample_fn: Callable, params: Any, windows: list[Mapping[str, Any]], rng: Any) -> dict[str, Any]:
    """Held-out action MSE / L1 (normalized space, action-mask dims) of `sample_fn` on batch-1 windows,
    with the flow noise of window i from fold_in(rng, i); plus the all-zero prediction."""
    import jax
    from psr_train.policy import model_inputs

    model_acc, zero_acc = {}, {}
    t0 = time.perf_counter()
    for i, w in enumerate(windows):
        obs, sensors = model_inputs(w)
        pred = np.asarray(jax.device_get(sample_fn(params, jax.random.fold_in(rng, i), obs, sensors)))
        _add(model_acc, action_errors(pred, w))
        _add(zero_acc, action_errors(np.zeros_like(pred), w))
    return {"model": _finish(model_acc), "zero_action": _finish(zero_acc), "windows": len(windows),
            "seconds_per_window": (time.perf_counter() - t0) / max(len(windows), 1)}


def _configure_compile_cache(path: str | None, log: Callable[[str], None]) -> str | None:
    import jax

    if path is None:
        return None
    pathlib.Path(path).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    log(f"XLA compilation cache: {path}")
    return str(path)


def default_compile_cache() -> str:
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "psr-jax", "xla")


# -------------------------------------------------------------------------------------------------
# The pipeline


def run_demo(
    config: DemoConfig,
    out_dir: str | os.PathLike = DEFAULT_OUT,
    *,
    fixture: str | os.PathLike = DEFAULT_FIXTURE,
    compile_cache: str | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Runs every stage (see the module docstring) and writes `out_dir/summary.json`; returns the summary."""
    # MuJoCo picks its OpenGL backend when it is first imported; the sim renders offscreen (EGL) unless
    # the user chose another backend.
    os.environ.setdefault("MUJOCO_GL", "egl")
    wall0 = time.perf_counter()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fixture = pathlib.Path(fixture)
    if not (fixture / "meta.json").is_file() or not (fixture / "params").is_dir():
        raise FileNotFoundError(f"openpi fixture not found at {fixture} (needs meta.json and params/); pass --fixture")
    cache = _configure_compile_cache(compile_cache, log)

    import jax
    import jax.numpy as jnp
    from psr_eval.sim.env import SimConfig, SimEnv
    from psr_eval.sim.evaluate import evaluate
    from psr_eval.sim.experts import make_scripted_policy
    from psr_eval.sim.generate import expert_episodes
    from psr_train.loop import OptimizerConfig, train_loop
    from psr_train.policy import PSRPolicy, make_sample_fn, model_inputs, save_policy

    from openpi_bridge.checkpoint import load_params
    from openpi_bridge.config import Pi05Config
    from openpi_bridge.tokenizer import PaligemmaTokenizer
    from psr_jax import partition
    from psr_jax.data.loader import LoaderConfig, WindowLoader
    from psr_jax.data.normalization import TaskNormalizer
    from psr_jax.data.rlds import HELDOUT, TRAIN, RLDSDataset, write_dataset
    from psr_jax.data.windowing import WindowConfig
    from psr_jax.psr_vla import PSRVLA, tiny_config_for

    c = config
    records: list[StageRecord] = []
    summary: dict[str, Any] = {
        "config": dataclasses.asdict(c),
        "environment": {
            "python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(), "compile_cache": cache,
            "fixture": str(fixture),
        },
    }
    # rbg keys (XLA's RngBitGenerator): on a CPU they compile about twice as fast as threefry's unrolled
    # hash (measured: the PSR init 29 s -> 14 s); the demo needs reproducible draws, not threefry's values.
    key = jax.random.key(c.seed, impl="rbg")
    k_init, k_s1, k_s2 = jax.random.split(key, 3)
    k_policy = jax.random.fold_in(key, 13)  # the closed-loop flow noise (saved with the policy)

    # ---------------------------------------------------------------- 1. demonstrations -> RLDS
    with _stage(records, "data", f"data: {c.episodes} expert demonstrations of {c.task} ({c.image_size} px)", log):
        trials: list[Any] = []  # the writer keeps stdout quiet while it consumes the episodes: report after
        t0 = time.perf_counter()
        dataset_dir = write_dataset(
            out / "dataset",
            expert_episodes(c.task, episodes=c.episodes, seed=c.data_seed, image_size=c.image_size,
                            on_episode=lambda trial, n: trials.append(trial)),
            name=f"psr_demo_{c.task}", heldout_fraction=c.heldout_fraction, overwrite=True,
        )
        seconds = time.perf_counter() - t0
        log(f"    {len(trials)} expert attempts (seeds {trials[0].seed}..{trials[-1].seed}): "
            f"{sum(t.success for t in trials)} succeeded, {sum(t.steps for t in trials)} steps, "
            f"{seconds / len(trials):.2f} s per episode (simulation, rendering, writing)")
        ds = RLDSDataset(dataset_dir)
        normalizer = TaskNormalizer({t: ds.norm_stats(t) for t in ds.tasks})
        steps = {s: [int(e["num_steps"]) if "num_steps" in e else None for e in ds.entries(s)] for s in ds.splits}
        data_info = {"dir": str(dataset_dir), "attempts": len(trials), "seconds_per_episode": seconds / len(trials),
                     "episodes": {s: len(ds.entries(s)) for s in ds.splits}}
        if all(v is not None for vs in steps.values() for v in vs):
            data_info["steps"] = {s: sum(vs) for s, vs in steps.items()}
        log(f"    dataset {dataset_dir}: " + ", ".join(f"{s} {n} episodes" for s, n in data_info["episodes"].items()))
        summary["data"] = data_info

    # ---------------------------------------------------------------- 2. pi0.5 checkpoint, tokenizer
    with _stage(records, "pi05", f"pi0.5: openpi checkpoint {fixture.name}, tokenizer, sampling", log):
        pi05_config = Pi05Config.from_fixture_meta(json.loads((fixture / "meta.json").read_text()))
        base = tiny_config_for(pi05_config)
        first = next(ds.episodes(TRAIN))
        psr_config = base.psr.replace(
            history=c.history, ft_channels=first.ft.shape[1], effort_channels=first.joint_effort.shape[1],
        )
        model = PSRVLA(base.replace(psr=psr_config), remat=False)  # tiny: memory is no concern, speed is
        pi05_params = load_params(fixture / "params", model.pi05.abstract_params(), dtype=jnp.float32)
        log(f"    pi0.5 {count_params(pi05_params):,} parameters; action horizon {pi05_config.action_horizon}, "
            f"action dim {pi05_config.action_dim}, images {pi05_config.image_resolution}, "
            f"vocabulary {pi05_config.vocab_size}, prompt {pi05_config.max_token_len} tokens")

        sentences = prompt_sentences(ds.episodes(TRAIN), normalizer)
        vocab = min(c.tokenizer_vocab, pi05_config.vocab_size)
        tok_path = train_tokenizer(sentences, out / "tokenizer" / "demo_spm", vocab)
        tokenizer = PaligemmaTokenizer(tok_path, max_len=pi05_config.max_token_len)
        lengths = [len(tokenizer.encode(s, add_bos=True)) for s in sentences]
        if tokenizer.vocab_size > pi05_config.vocab_size:
            raise RuntimeError(f"tokenizer has {tokenizer.vocab_size} pieces, the checkpoint embeds {pi05_config.vocab_size}")
        log(f"    tokenizer {tok_path.name}: {tokenizer.vocab_size} pieces from {len(sentences)} prompts; prompt tokens "
            f"median {int(np.median(lengths))}, max {max(lengths)} of {pi05_config.max_token_len}")

        window_config = WindowConfig.from_psr(psr_config, image_size=pi05_config.image_resolution)
        train_loader = WindowLoader(ds, window_config, LoaderConfig(batch_size=c.batch_size, seed=c.seed, split=TRAIN),
                                    normalizer=normalizer, tokenizer=tokenizer.tokenize)
        held_loader = WindowLoader(ds, window_config,
                                   LoaderConfig(batch_size=c.batch_size, seed=c.seed + 1, split=HELDOUT, prefetch=0,
                                                num_epochs=1), normalizer=normalizer, tokenizer=tokenizer.tokenize)
        if held_loader.batches_per_epoch < c.heldout_batches:
            raise ConfigError(f"held-out split has {held_loader.num_windows} windows, fewer than heldout_batches x "
                             f"batch_size = {c.heldout_batches * c.batch_size}")
        held_batches = [held_loader.build_batch(0, b) for b in range(c.heldout_batches)]
        held_loader.close()
        held_windows = [slice_batch(held_batches[i // c.batch_size], i % c.batch_size)
                        for i in range(c.heldout_action_windows)]

        pi05 = model.pi05
        pi05_sample = jax.jit(lambda p, rng, obs: pi05.sample_actions(p, rng, obs, num_steps=c.flow_steps))
        obs0, sensors0 = model_inputs(held_windows[0])
        rng0 = jax.random.fold_in(key, 7)
        pi05_actions, t_first = _timed(lambda: pi05_sample(pi05_params, rng0, obs0))
        _, t_again = _timed(lambda: pi05_sample(pi05_params, rng0, obs0))
        pi05_actions = np.asarray(pi05_actions)
        log(f"    pi0.5 alone sample_actions ({c.flow_steps} steps, batch 1): shape {tuple(pi05_actions.shape)}, "
            f"{t_first:.2f} s first call (compile), {t_again * 1e3:.0f} ms after; |a| max {np.abs(pi05_actions).max():.3f}")
        summary["pi05"] = {
            "parameters": count_params(pi05_params), "action_horizon": pi05_config.action_horizon,
            "action_dim": pi05_config.action_dim, "image_resolution": list(pi05_config.image_resolution),
            "vocab_size": pi05_config.vocab_size, "max_token_len": pi05_config.max_token_len,
            "tokenizer": {"path": str(tok_path), "pieces": tokenizer.vocab_size, "prompts": len(sentences),
                          "tokens_median": float(np.median(lengths)), "tokens_max": int(max(lengths))},
            "sample_actions": {"shape": list(pi05_actions.shape), "first_call_s": t_first, "call_s": t_again,
                               "abs_max": float(np.abs(pi05_actions).max())},
        }

    # ---------------------------------------------------------------- 3. PSR-VLA
    with _stage(records, "psr_vla", "PSR-VLA: tiny PSR encoder + injections on that pi0.5", log):
        psr_params, t_init = _timed(lambda: jax.jit(model.init_psr)(k_init))
        params = {**pi05_params, **psr_params}
        counts = {g: count_params(sub) for g, sub in partition.groups(params).items()}
        log(f"    init {t_init:.1f} s; parameters " + ", ".join(f"{g} {n:,}" for g, n in counts.items()))
        log(f"    PSR: h {psr_config.history}, k = p {psr_config.horizon}, F/T {psr_config.ft_channels}, effort "
            f"{psr_config.effort_channels}, width {psr_config.width}, {psr_config.num_layers} layers, "
            f"injection after expert layers {model.sites.layers}")
        vla_sample = make_sample_fn(model, c.flow_steps)
        vla_actions, t_first_vla = _timed(lambda: vla_sample(params, rng0, obs0, sensors0))
        identity = float(np.max(np.abs(np.asarray(vla_actions) - pi05_actions)))
        log(f"    identity at init: max |PSR-VLA - pi0.5| = {identity:.2e} on the same noise "
            f"(first call {t_first_vla:.1f} s)")
        summary["psr_vla"] = {
            "parameters": counts, "init_s": t_init, "identity_max_abs": identity,
            "injection_layers": list(model.sites.layers),
            "psr": {k: getattr(psr_config, k) for k in ("history", "horizon", "ft_channels", "effort_channels",
                                                         "action_dim", "width", "num_layers", "num_tokens")},
        }

    stage1_loss, stage2_loss = make_loss_fns(model)

    # ---------------------------------------------------------------- 4. Stage 1
    def train_stage(stage, loss_fn, lr, steps, rng):
        """One training stage: the stage's trainable/frozen split, warmup + cosine AdamW, the shared loop."""
        opt = OptimizerConfig(peak_lr=lr, end_lr=lr / 10, warmup_steps=c.warmup_steps,
                              decay_steps=max(steps, c.warmup_steps + 1))
        trainable, frozen = partition.split(params, stage)
        log(f"    trainable {count_params(trainable):,} parameters ({', '.join(sorted(trainable))}); frozen "
            f"{count_params(frozen):,} ({', '.join(sorted(frozen))})")
        result = train_loop(loss_fn, trainable, frozen, opt.make(), train_loader, num_steps=steps, rng=rng,
                            schedule=opt.schedule(), log=log)
        return trainable, result

    with _stage(records, "stage1", f"Stage 1: encoder + decoder, pi0.5 frozen, {c.steps_stage1} steps of batch "
                f"{c.batch_size}", log):
        eval1 = make_stage1_eval(model)
        before1 = stage1_heldout(eval1, params, held_batches)
        trainable, result1 = train_stage("stage1", stage1_loss, c.lr_stage1, c.steps_stage1, k_s1)
        params = result1.params
        after1 = stage1_heldout(eval1, params, held_batches)
        log(f"    held-out ({c.heldout_batches * c.batch_size} windows), MSE in normalized space:")
        log(f"      {'target':<14}{'untrained':>11}{'trained':>11}{'persistence':>13}{'trained/pers.':>15}")
        for k, v in after1.items():
            log(f"      {k:<14}{before1[k]['mse']:>11.4f}{v['mse']:>11.4f}{v['persistence_mse']:>13.4f}{v['ratio']:>15.3f}")
        summary["stage1"] = {
            "steps": c.steps_stage1, "batch_size": c.batch_size, "trainable_parameters": count_params(trainable),
            "first_loss": result1.history[0]["loss"], "final_loss": result1.final["loss"],
            "loss": [r["loss"] for r in result1.history], "first_step_s": result1.first_step_s,
            "step_s": result1.step_s, "heldout_windows": c.heldout_batches * c.batch_size,
            "heldout_untrained": before1, "heldout": after1,
        }

    # ---------------------------------------------------------------- 5. Stage 2
    with _stage(records, "stage2", f"Stage 2: all but the decoder, {c.steps_stage2} steps of batch {c.batch_size}",
                log):
        k_actions = jax.random.fold_in(key, 11)  # the same noise before and after Stage 2
        before2 = action_metrics(vla_sample, params, held_windows, k_actions)
        trainable, result2 = train_stage("stage2", stage2_loss, c.lr_stage2, c.steps_stage2, k_s2)
        params = result2.params
        after2 = action_metrics(vla_sample, params, held_windows, k_actions)
        log(f"    held-out actions ({len(held_windows)} windows, normalized space, action-mask dims):")
        log(f"      {'':<34}{'MSE':>9}{'L1':>9}")
        for label, m in (("pi0.5 = PSR-VLA before Stage 2", before2["model"]), ("PSR-VLA after Stage 2", after2["model"]),
                         ("zero action", after2["zero_action"])):
            log(f"      {label:<34}{m['mse']:>9.4f}{m['l1']:>9.4f}")
        summary["stage2"] = {
            "steps": c.steps_stage2, "batch_size": c.batch_size, "trainable_parameters": count_params(trainable),
            "first_loss": result2.history[0]["loss"], "final_loss": result2.final["loss"],
            "loss": [r["loss"] for r in result2.history], "first_step_s": result2.first_step_s,
            "step_s": result2.step_s, "heldout_actions_before": before2, "heldout_actions": after2,
        }
        t0 = time.perf_counter()
        policy_dir = save_policy(out / "policy", model=model, params=params, task=c.task,
                                 norm_stats_dir_or_stats=normalizer.task_stats(c.task), tokenizer_model_path=tok_path,
                                 window_config=window_config, num_steps=c.flow_steps, rng=k_policy, overwrite=True)
        eval_argv = ["psr", "sim", "eval", "--task", c.task, "--policy", str(policy_dir), "--episodes",
                     str(c.eval_episodes), "--seed", str(c.eval_seed), "--replan-interval", str(c.replan_interval),
                     "--image-size", str(c.image_size)]
        if c.eval_max_steps is not None:
            eval_argv += ["--max-steps", str(c.eval_max_steps)]
        summary["policy"] = {"dir": str(policy_dir), "eval_command": shlex.join(eval_argv),
                             "save_s": time.perf_counter() - t0}
        log(f"    saved the trained policy to {policy_dir} in {summary['policy']['save_s']:.1f} s")
    train_loader.close()

    # ---------------------------------------------------------------- 6. closed loop
    with _stage(records, "closed_loop", f"closed loop: {c.eval_episodes} episodes of {c.task}, replan every "
                f"{c.replan_interval} steps", log):
        closed: dict[str, Any] = {}
        with SimEnv(c.task, SimConfig(image_size=c.image_size, max_steps=c.eval_max_steps)) as env:
            policy = PSRPolicy(model, params, normalizer=normalizer, task=c.task, tokenizer=tokenizer.tokenize,
                               window_config=window_config, sample_fn=vla_sample, rng=k_policy)
            contenders = [("psr_vla", policy)]
            if c.reference_expert:
                contenders.append(("scripted", make_scripted_policy(c.task, "scripted", env.kinematics)))
            for name, pol in contenders:
                t0 = time.perf_counter()
                result = evaluate(env, pol, episodes=c.eval_episodes, seed=c.eval_seed, replan_interval=c.replan_interval,
                                  policy_name=name,
                                  progress=lambda t, name=name: log(f"    {name} seed {t.seed}: "
                                                                    f"{'success' if t.success else t.failure} after "
                                                                    f"{t.steps} steps, {t.infer_calls} infer calls"))
                lo, hi = result.wilson95
                closed[name] = {**result.to_json(), "seconds": time.perf_counter() - t0}
                log(f"    {name}: {result.successes}/{len(result.trials)} = {result.success_rate:.2f} "
                    f"(95% Wilson [{lo:.3f}, {hi:.3f}]) in {closed[name]['seconds']:.1f} s")
        summary["closed_loop"] = {"replan_interval": c.replan_interval, "eval_seed": c.eval_seed, **closed}

    summary["stages"] = {r.name: r.to_json() for r in records}
    summary["total_wall_s"] = time.perf_counter() - wall0
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default) + "\n")
    log("\n" + format_table(summary))
    log(f"\nwrote {out / 'summary.json'}")
    log(f"closed loop again from the saved policy: {summary['policy']['eval_command']}")
    return summary


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-serializable: {type(x).__name__}")


def format_table(summary: Mapping[str, Any]) -> str:
    """The short per-stage table the demo prints at the end."""
    s = summary
    s1, s2, cl = s["stage1"], s["stage2"], s["closed_loop"]
    ours = cl["psr_vla"]
    h1 = s1["heldout"]
    rows = [
        ("data", f"{sum(s['data']['episodes'].values())} episodes ({s['data']['episodes'].get('heldout', 0)} held out)"),
        ("pi05", f"pi0.5 sample_actions {tuple(s['pi05']['sample_actions']['shape'])} in "
                  f"{s['pi05']['sample_actions']['call_s'] * 1e3:.0f} ms"),
        ("psr_vla", f"identity at init {s['psr_vla']['identity_max_abs']:.1e}; PSR params "
                    f"{sum(v for k, v in s['psr_vla']['parameters'].items() if k != 'pi05'):,}"),
        ("stage1", f"loss {s1['first_loss']:.3f} -> {s1['final_loss']:.3f}; held-out MSE / persistence: "
                   + ", ".join(f"{k} {v['mse']:.3f}/{v['persistence_mse']:.3f}" for k, v in h1.items())),
        ("stage2", f"loss {s2['first_loss']:.3f} -> {s2['final_loss']:.3f}; held-out action MSE "
                   f"{s2['heldout_actions_before']['model']['mse']:.3f} -> {s2['heldout_actions']['model']['mse']:.3f}, "
                   f"L1 {s2['heldout_actions_before']['model']['l1']:.3f} -> {s2['heldout_actions']['model']['l1']:.3f}"),
        ("closed_loop", f"success {ours['success_rate']:.2f} 95% Wilson [{ours['wilson95'][0]:.2f}, "
                        f"{ours['wilson95'][1]:.2f}]"
                        + (f"; scripted expert {cl['scripted']['success_rate']:.2f}" if "scripted" in cl else "")),
    ]
    lines = [f"{'stage':<12}{'wall s':>8}{'compiles':>10}{'load':>12}  result", "-" * 110]
    for name, text in rows:
        st = s["stages"][name]
        load = f"{st['load_avg_1m'][0]:.1f}/{st['load_avg_1m'][1]:.1f}"
        lines.append(f"{name:<12}{st['wall_s']:>8.1f}{st['compiles']:>10d}{load:>12}  {text}")
    lines.append(f"{'total':<12}{s['total_wall_s']:>8.1f}")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------------
# CLI


def _positive(value: str) -> int:
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return n


_FLAGS: tuple[tuple[str, str, Any], ...] = (
    # (flag, DemoConfig field, type)
    ("--steps-stage1", "steps_stage1", _positive),
    ("--steps-stage2", "steps_stage2", _positive),
    ("--episodes", "episodes", _positive),
    ("--batch-size", "batch_size", _positive),
    ("--image-size", "image_size", _positive),
    ("--history", "history", _positive),
    ("--eval-episodes", "eval_episodes", _positive),
    ("--replan-interval", "replan_interval", _positive),
    ("--seed", "seed", int),
)


def _run(args: argparse.Namespace) -> int:
    overrides = {field: getattr(args, field) for _, field, _ in _FLAGS if getattr(args, field) is not None}
    if args.no_reference_expert:
        overrides["reference_expert"] = False
    config = demo_preset(args.preset, **overrides)
    cache = None if args.no_compile_cache else (args.compile_cache or default_compile_cache())
    run_demo(config, args.out, fixture=args.fixture, compile_cache=cache, log=lambda s: print(s, flush=True))
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "demo", help="the whole pipeline on generated sim data: pi0.5 -> PSR-VLA -> Stage 1 -> Stage 2 -> closed loop",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--preset", default="default", help=f"demo size: {', '.join(PRESETS)}")
    for flag, field, typ in _FLAGS:
        p.add_argument(flag, dest=field, type=typ, default=None,
                       help=f"default: the preset's {field} ({getattr(DemoConfig(), field)} in 'default')")
    p.add_argument("--fixture", default=str(DEFAULT_FIXTURE), help="openpi pi0.5 checkpoint fixture directory")
    p.add_argument("--compile-cache", default=None, help="persistent XLA compilation cache directory "
                   "(default $JAX_COMPILATION_CACHE_DIR or ~/.cache/psr-jax/xla)")
    p.add_argument("--no-compile-cache", action="store_true", help="compile everything afresh")
    p.add_argument("--no-reference-expert", action="store_true", help="skip the scripted expert's closed-loop run")
    p.set_defaults(func=_run)


if __name__ == "__main__":  # python -m psr_train.demo [flags] == psr demo [flags]
    from psr_eval.cli import main

    sys.exit(main(["demo", *sys.argv[1:]]))
