"""The pure training step of both stages (paper Sec. III-D) and the two losses it minimizes.

    loss_fn(params, rng, batch) -> (loss, metrics)         params = merge(trainable, frozen), the full tree
    step(state, frozen, batch)  -> (state, metrics)        jitted with explicit shardings, state donated

Gradients are taken with respect to the trainable subtree only (`psr_jax.partition.split`): the frozen
part (pi0.5 in Stage 1) is an argument, never differentiated, and the optimizer holds no state for it
(ARCHITECTURE contract 4). Step n draws from `fold_in(key, n)` with the key stored in the state, so a
resumed run draws exactly what an uninterrupted one draws.

State, parameters and optimizer state follow the one sharding rule (`psr_jax.sharding.param_shardings`),
batches are split over both mesh axes (the step's in_shardings; activations then follow by GSPMD
propagation: no sharding constraint inside, no mesh context needed), metrics are replicated.

No einsums here; pytree letters: P trainable parameters, F frozen parameters.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from psr_jax import partition
from psr_jax import sharding as sh

Params = dict[str, Any]
Batch = Mapping[str, Any]
LossFn = Callable[[Params, jax.Array, Batch], tuple[jax.Array, Mapping[str, jax.Array]]]


def make_loss_fns(model: Any) -> dict[str, LossFn]:
    """{"stage1": Eq. (1) with pi0.5 frozen, "stage2": flow matching of the run's method}, both in
    the step's form `(params, rng, batch) -> (loss, metrics)`. The one place the model's losses are called."""
    from psr_jax.methods import stage2_loss_and_metrics
    from psr_jax.model_inputs import model_inputs, training_targets

    def stage1(params: Params, rng: jax.Array, batch: Batch):
        obs, sensors = model_inputs(batch)
        # train=True: openpi's image augmentation and the config's dropout, keys derived from the step key.
        loss, metrics = model.stage1_loss(params, obs, sensors, training_targets(batch), rng=rng, train=True)
        return loss, dict(metrics)

    def stage2(params: Params, rng: jax.Array, batch: Batch):
        obs, sensors = model_inputs(batch)
        # Every method's loss and its router diagnostics (expert loads of each MoE: PSR-VLA's encoder,
        # ForceVLA's FVLMoE, ForceVLA2's cross-scale MoE); `flow_mse` is the flow-matching term alone.
        per_step, metrics = stage2_loss_and_metrics(model, params, rng, obs, sensors, batch["actions"], train=True)
        return jnp.mean(per_step), dict(metrics)

    return {"stage1": stage1, "stage2": stage2}


@struct.dataclass
class TrainState:
    """Everything that changes from step to step (and all a checkpoint needs besides the loader)."""

    step: jax.Array  # int32[]
    trainable: Params
    opt_state: optax.OptState
    rng: jax.Array  # uint32 key data of the run's key (constant; step n uses fold_in(key, n))
    # Exponential moving average of the trainable parameters (optimizer.ema_decay; None: off), as openpi
    # keeps it for pi0.5 fine-tuning: ema_0 = trainable_0, ema_n+1 = d ema_n + (1 - d) trainable_n+1.
    # What a run serves and evaluates when present (`served_trainable`).
    ema: Params | None = None


def served_trainable(state: TrainState) -> Params:
    """The trainable parameters a run evaluates, serves and hands on: the EMA when the run keeps one."""
    return state.trainable if state.ema is None else state.ema


def abstract_state(trainable: Params, optimizer: optax.GradientTransformation, rng_data: Any, *,
                   ema: bool = False) -> TrainState:
    """The state's shapes and dtypes (no arrays) for a trainable tree of arrays or ShapeDtypeStructs
    (`ema`: with the parameters' moving average)."""
    def fresh(t, r):
        return TrainState(step=jnp.zeros((), jnp.int32), trainable=t, opt_state=optimizer.init(t), rng=r,
                          ema=t if ema else None)

    return jax.eval_shape(fresh, trainable, rng_data)


def state_shardings(state: TrainState, mesh: jax.sharding.Mesh, min_size: int) -> TrainState:
    """The one rule over the whole state: parameters and both Adam moments sharded alike, scalars replicated."""
    return sh.param_shardings(state, mesh, min_size)


def init_state(trainable: Params, optimizer: optax.GradientTransformation, rng_data: jax.Array,
               shardings: TrainState, *, ema: bool = False) -> TrainState:
    """A fresh state placed by `shardings` (one compiled program; the trainable leaves are copied, so the
    caller's arrays survive the donating step). `ema`: the moving average starts at the parameters."""
    def fresh(t, r):
        t = jax.tree.map(jnp.copy, t)
        return TrainState(step=jnp.zeros((), jnp.int32), trainable=t, opt_state=optimizer.init(t), rng=r,
                          ema=jax.tree.map(jnp.copy, t) if ema else None)

    return jax.jit(fresh, out_shardings=shardings)(trainable, rng_data)


def make_train_step(
    loss_fn: LossFn,
    optimizer: optax.GradientTransformation,
    schedule: optax.Schedule,
    *,
    rng_impl: str,
    mesh: jax.sharding.Mesh,
    state_sharding: TrainState,
    frozen_sharding: Any,
    batch_sharding: Any,
    keep_unused: bool = False,
    ema_decay: float | None = None,
) -> Callable[[TrainState, Params, Batch], tuple[TrainState, dict[str, jax.Array]]]:
    """The jitted `step(state, frozen, batch) -> (state, metrics)` (explicit in/out shardings, state donated).

    metrics = the loss's metrics + `loss`, `grad_norm`, `param_norm` (trainable part, before the update)
    and `learning_rate` (the schedule at this step). `keep_unused` keeps frozen leaves the loss ignores in
    the program (bench/memory.py: what a program that passes them holds). `ema_decay` updates the state's
    moving average (a state with one needs it) after the optimizer step, in float32."""

    def step(state: TrainState, frozen: Params, batch: Batch):
        step_rng = jax.random.fold_in(jax.random.wrap_key_data(state.rng, impl=rng_impl), state.step)

        def loss_of(trainable: Params):
            return loss_fn(partition.merge(trainable, frozen), step_rng, batch)

        (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state.trainable)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        trainable = optax.apply_updates(state.trainable, updates)
        ema = state.ema
        if ema is not None:
            if ema_decay is None:
                raise ValueError("make_train_step: the state keeps an EMA; pass its ema_decay")
            ema = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, ema, trainable)
        out = {**metrics, "loss": loss, "grad_norm": optax.tree.norm(grads),
               "param_norm": optax.tree.norm(state.trainable), "learning_rate": schedule(state.step)}
        return state.replace(step=state.step + 1, trainable=trainable, opt_state=opt_state, ema=ema), out

    replicated = sh.replicated(mesh)
    return jax.jit(step, in_shardings=(state_sharding, frozen_sharding, batch_sharding),
                   out_shardings=(state_sharding, replicated), donate_argnums=(0,), keep_unused=keep_unused)
