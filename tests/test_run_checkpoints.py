"""RunCheckpoints (psr_train.checkpoints): a resumed run opens a fresh manager, and its shape check must still
run, naming exactly the leaves that differ (optax's NamedTuple states included)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
import pytest
from psr_train.checkpoints import CheckpointError, RunCheckpoints
from psr_train.step import TrainState

OPTIMIZER = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(1e-3))


def state_of(a_shape: tuple[int, ...]) -> TrainState:
    params = {"a": jnp.ones(a_shape), "b": {"c": jnp.zeros((4,))}}
    return TrainState(step=jnp.int32(3), trainable=params, opt_state=OPTIMIZER.init(params),
                      rng=jnp.zeros((2,), jnp.uint32))


def abstract(state: TrainState):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)


@pytest.fixture
def saved(tmp_path):
    ckpts = RunCheckpoints(tmp_path, save_every=1, keep=2)
    ckpts.save(1, state_of((2, 3)), {"position": 7}, {"seed": 0})
    ckpts.close()
    return tmp_path


def test_a_fresh_manager_restores_the_state_and_the_loader(saved):
    ckpts = RunCheckpoints(saved, save_every=1, keep=2)
    try:
        state, loader = ckpts.restore(1, abstract(state_of((2, 3))))
    finally:
        ckpts.close()
    assert loader == {"position": 7}
    assert int(state.step) == 3 and state.trainable["a"].shape == (2, 3)


def test_a_fresh_manager_names_every_leaf_that_does_not_fit_and_only_those(saved):
    ckpts = RunCheckpoints(saved, save_every=1, keep=2)
    try:
        with pytest.raises(CheckpointError) as err:
            ckpts.restore(1, abstract(state_of((2, 5))))
    finally:
        ckpts.close()
    message = str(err.value)
    assert "does not fit this run" in message and "missing" not in message and "unexpected" not in message
    differing = sorted(part.split(":")[0].strip() for part in message.split("does not fit this run:")[1].split(";"))
    assert differing == ["opt_state/1/0/mu/a", "opt_state/1/0/nu/a", "trainable/a"]
