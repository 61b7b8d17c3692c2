"""RunCheckpoints (psr_train.checkpoints): a resumed run opens a fresh manager, and its shape check must still
run, naming exactly the leaves that differ (optax's NamedTuple states included)."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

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


_FAILED_READS = textwrap.dedent("""
    import asyncio, gc, json, pathlib, sys, time
    import jax, jax.numpy as jnp, numpy as np
    from psr_train.checkpoints import CheckpointError, RunCheckpoints

    def alive():
        return [o for o in gc.get_objects() if isinstance(o, asyncio.Future)]

    root, out = pathlib.Path(sys.argv[1]), {}
    state = {f"w{i}": jnp.asarray(np.random.RandomState(i).standard_normal((64, 64 + i)), jnp.float32)
             for i in range(12)}
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    late = []
    sys.unraisablehook = lambda u: late.append(repr(u.exc_value))
    # "metadata": every data file cut to a third (the shape check's metadata read fails); "arrays": only the
    # array data cut in half (the metadata reads, the restore fails).
    for case, keep, where in (("metadata", 1 / 3, "state"), ("arrays", 1 / 2, "ocdbt.process_0")):
        run = root / case
        ckpts = RunCheckpoints(run, save_every=1, keep=2)
        ckpts.save(1, state, {"position": 1}, {"seed": 0})
        ckpts.close()
        for f in (run / "checkpoints" / "1" / "state").rglob("*"):
            if f.is_file() and f.parent.name == "d" and where in str(f):
                f.write_bytes(f.read_bytes()[: int(f.stat().st_size * keep)])
        errors, pending, unretrieved, message = 0, 0, 0, ""
        for _ in range(3):
            ckpts = RunCheckpoints(run, save_every=1, keep=2)
            try:
                ckpts.restore(1, abstract)
            except CheckpointError as e:
                errors, message = errors + 1, str(e)
            finally:
                ckpts.close()
            futures = alive()  # right after the raise, before anything is collected
            pending += sum(not f.done() for f in futures)
            unretrieved += sum(f.done() and not f.cancelled() and f._log_traceback for f in futures)
        out[case] = {"errors": errors, "pending": pending, "unretrieved": unretrieved, "message": message}
    time.sleep(0.5)
    gc.collect()
    out["late"] = late
    print(json.dumps(out))
""")


def test_a_corrupt_checkpoints_failed_read_ends_quietly(tmp_path):
    """A truncated run checkpoint is one CheckpointError, and its failed read waits for orbax's other
    in-flight reads (`openpi_bridge.checkpoint.settled_reads`): no future is left pending or holding an
    unretrieved exception, and no callback fires later on the closed event loop ("Event loop is closed",
    which `psr train` printed after its one-line error). Both reads of a resume: the shape check's metadata
    and the restore itself, three failed reads each in one process."""
    run = subprocess.run([sys.executable, "-c", _FAILED_READS, str(tmp_path)], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "PYTHONPATH": str(pathlib.Path(__file__).resolve().parents[1])})
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout.splitlines()[-1])
    assert out["late"] == [], run.stderr
    for case, words in (("metadata", "is unreadable"), ("arrays", "is corrupt or unreadable")):
        message = out[case].pop("message")
        assert out[case] == {"errors": 3, "pending": 0, "unretrieved": 0}, (case, run.stderr)
        assert words in message and str(tmp_path / case / "checkpoints" / "1") in message, message
    assert "Traceback" not in run.stderr and "never retrieved" not in run.stderr, run.stderr
