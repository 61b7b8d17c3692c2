"""One jitted training step and a small loop around it, shared by Stage 1 and Stage 2 (paper Sec. III-D).

Both stages are "minimize a loss over a trainable part of the PSR-VLA parameter tree while the rest stays
fixed"; only the loss and the split differ (`psr_jax.partition.split(params, "stage1" | "stage2")`):

    loss_fn(params, rng, batch) -> (loss, metrics)      params = merge(trainable, frozen), the full tree
    step(state, frozen, batch) -> (state, metrics)      grads w.r.t. `trainable` only (contract 4: the
                                                        frozen part is never differentiated and the
                                                        optimizer holds no state for it)

The step folds the step count into the run's key (`fold_in(rng, step)`, as openpi and big_vision do), so
step n draws the same flow-matching noise and time whether or not the run was interrupted before it.
It is compiled once per batch shape: keep batches shape-static (the loader drops partial batches).

Learning rate: linear warmup to `peak_lr`, then cosine decay to `end_lr` (the paper's schedule shape:
5k warmup steps to 2e-5, cosine over 50k steps to 2e-6), AdamW, optional global-norm clipping.

No einsums here; pytree letters: P parameters (trainable), F frozen parameters.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from psr_jax import partition

Params = dict[str, Any]
Batch = Any
LossFn = Callable[[Params, jax.Array, Batch], tuple[jax.Array, Mapping[str, jax.Array]]]


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW with warmup + cosine decay (the paper's recipe; the demo shrinks the step counts)."""

    peak_lr: float = 2e-5  # paper: 2e-5 after warmup
    end_lr: float = 2e-6  # paper: cosine to 2e-6
    warmup_steps: int = 5_000  # paper: 5,000
    decay_steps: int = 50_000  # paper: cosine over 50,000 steps (warmup included, optax's convention)
    weight_decay: float = 1e-10  # our choice: openpi's AdamW default (effectively none)
    b1: float = 0.9  # openpi's AdamW defaults
    b2: float = 0.95
    eps: float = 1e-8
    clip_global_norm: float | None = 1.0  # openpi clips gradients at global norm 1.0

    def __post_init__(self) -> None:
        if not self.peak_lr > 0 or self.end_lr < 0:
            raise ValueError(f"OptimizerConfig: need peak_lr > 0 and end_lr >= 0, got {self.peak_lr}, {self.end_lr}")
        if self.warmup_steps < 0 or self.decay_steps <= self.warmup_steps:
            raise ValueError(
                f"OptimizerConfig: need 0 <= warmup_steps < decay_steps, got {self.warmup_steps}, {self.decay_steps}"
            )
        if self.clip_global_norm is not None and not self.clip_global_norm > 0:
            raise ValueError(f"OptimizerConfig.clip_global_norm must be > 0 or None, got {self.clip_global_norm}")

    def replace(self, **changes: Any) -> OptimizerConfig:
        return dataclasses.replace(self, **changes)

    def schedule(self) -> optax.Schedule:
        return optax.warmup_cosine_decay_schedule(
            init_value=0.0,
            peak_value=self.peak_lr,
            warmup_steps=self.warmup_steps,
            decay_steps=self.decay_steps,
            end_value=self.end_lr,
        )

    def make(self) -> optax.GradientTransformation:
        adamw = optax.adamw(self.schedule(), b1=self.b1, b2=self.b2, eps=self.eps, weight_decay=self.weight_decay)
        if self.clip_global_norm is None:
            return adamw
        return optax.chain(optax.clip_by_global_norm(self.clip_global_norm), adamw)


@struct.dataclass
class TrainState:
    """What changes from step to step: the step count, the trainable subtree and its optimizer state."""

    step: jax.Array  # int32[]
    trainable: Params
    opt_state: optax.OptState


def init_state(trainable: Params, optimizer: optax.GradientTransformation) -> TrainState:
    """Optimizer state for the trainable subtree only (frozen leaves get none, contract 4).

    The trainable leaves are copied (a jitted function's outputs are fresh buffers): the step donates the
    state, and the caller's arrays must survive. One compiled program instead of one eager op per leaf.
    """

    def fresh(trainable: Params) -> TrainState:
        trainable = jax.tree.map(jnp.copy, trainable)
        return TrainState(step=jnp.zeros((), jnp.int32), trainable=trainable, opt_state=optimizer.init(trainable))

    return jax.jit(fresh)(trainable)


def make_train_step(
    loss_fn: LossFn, optimizer: optax.GradientTransformation, rng: jax.Array, *, donate: bool = True
) -> Callable[[TrainState, Params, Batch], tuple[TrainState, dict[str, jax.Array]]]:
    """The jitted `step(state, frozen, batch) -> (state, metrics)`.

    metrics = the loss function's metrics, plus `loss`, `grad_norm`, `param_norm` (of the trainable part,
    before the update, openpi's logging) and `learning_rate`.
    """

    def step(state: TrainState, frozen: Params, batch: Batch) -> tuple[TrainState, dict[str, jax.Array]]:
        step_rng = jax.random.fold_in(rng, state.step)

        def loss_of(trainable: Params):
            return loss_fn(partition.merge(trainable, frozen), step_rng, batch)

        (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state.trainable)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        trainable = optax.apply_updates(state.trainable, updates)
        out = {
            **metrics,
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
            "param_norm": optax.tree.norm(state.trainable),
        }
        return TrainState(step=state.step + 1, trainable=trainable, opt_state=opt_state), out

    # donate the state: its buffers are reused for the next state (halves peak parameter memory).
    return jax.jit(step, donate_argnums=(0,) if donate else ())


@dataclasses.dataclass(frozen=True)
class LoopResult:
    """The trained parameters (full tree) and one metrics row per step (floats)."""

    params: Params
    history: tuple[dict[str, float], ...]
    first_step_s: float  # wall time of step 1 (compile included)
    step_s: float  # median wall time of the later steps (nan with a single step)

    @property
    def final(self) -> dict[str, float]:
        return self.history[-1]


def train_loop(
    loss_fn: LossFn,
    trainable: Params,
    frozen: Params,
    optimizer: optax.GradientTransformation,
    batches: Iterable[Batch],
    *,
    num_steps: int,
    rng: jax.Array,
    schedule: optax.Schedule | None = None,
    log_every: int = 10,
    log: Callable[[str], None] | None = print,
) -> LoopResult:
    """`num_steps` steps of `make_train_step(loss_fn, optimizer, rng)` over `batches`.

    Fails fast (RuntimeError naming the step and metric) on a non-finite loss or gradient norm.
    `schedule`, if given, adds `learning_rate` to the metrics (for logging).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    step_fn = make_train_step(loss_fn, optimizer, rng)
    state = init_state(trainable, optimizer)
    history: list[dict[str, float]] = []
    times: list[float] = []
    it = iter(batches)
    for n in range(num_steps):
        try:
            batch = next(it)
        except StopIteration:
            raise RuntimeError(f"train_loop: the batch iterator ended after {n} of {num_steps} steps") from None
        t0 = time.perf_counter()
        state, metrics = step_fn(state, frozen, batch)
        # Scalars only (per-layer vectors such as MoE expert loads stay out of the log); blocks on the step.
        row = {k: float(v) for k, v in jax.device_get(metrics).items() if np.ndim(v) == 0}
        times.append(time.perf_counter() - t0)
        if schedule is not None:
            row["learning_rate"] = float(schedule(n))
        for key in ("loss", "grad_norm"):
            if not math.isfinite(row[key]):
                raise RuntimeError(f"train_loop: {key} became {row[key]} at step {n + 1}")
        history.append(row)
        if log is not None and (n == 0 or (n + 1) % log_every == 0 or n + 1 == num_steps):
            lr = f"  lr {row['learning_rate']:.2e}" if "learning_rate" in row else ""
            log(f"  step {n + 1:4d}/{num_steps}  loss {row['loss']:.4f}  grad_norm {row['grad_norm']:.3f}{lr}  "
                f"{times[-1]:.2f} s")
    params = partition.merge(jax.device_get(state.trainable), frozen)
    later = float(np.median(times[1:])) if len(times) > 1 else float("nan")
    return LoopResult(params=params, history=tuple(history), first_step_s=times[0], step_s=later)
