"""bench/memory.py's bookkeeping: what each stage's step holds, and the per-device byte formula.

The paper-size numbers come from running the bench itself (minutes of compiling); these tests check, at
the `dummy` preset and without compiling a train step, that the trees it lowers are the right ones, and
on a tiny compiled program that argument + output + temp - alias is what `memory_of` reports.
"""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from psr_jax import partition
from psr_jax.psr_vla import PSRVLA, vla_preset

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load_bench():
    spec = importlib.util.spec_from_file_location("bench_memory", ROOT / "bench" / "memory.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


bench = _load_bench()


@pytest.fixture(scope="module")
def model():
    return PSRVLA(vla_preset("dummy"))


def test_stage_trees_hold_what_each_stage_needs(model):
    t1, f1 = bench.stage_trees(model, "stage1", frozen_dtype=jnp.bfloat16, frozen="used")
    assert set(t1) == {"psr_encoder", "psr_decoder"}
    assert set(f1) == {"PaliGemma"} and set(f1["PaliGemma"]) == {"img"}  # SigLIP only
    assert {x.dtype for x in jax.tree.leaves(t1)} == {jnp.dtype(jnp.float32)}
    assert {x.dtype for x in jax.tree.leaves(f1)} == {jnp.dtype(jnp.bfloat16)}
    _, f1_all = bench.stage_trees(model, "stage1", frozen_dtype=jnp.float32, frozen="all")
    assert set(f1_all) == set(partition.PI05_KEYS) and bench.count(f1_all) > bench.count(f1)
    t2, f2 = bench.stage_trees(model, "stage2", frozen_dtype=jnp.bfloat16, frozen="all")
    assert f2 == {} and set(t2) == set(partition.PI05_KEYS) | {"psr_encoder", "psr_injection"}  # no decoder
    # optimizer state: Adam's two moments of the trainable leaves, nothing for frozen ones
    opt = jax.eval_shape(bench.paper_optimizer().init, t1)
    moments = sum(math.prod(x.shape) for x in jax.tree.leaves(opt) if jnp.issubdtype(x.dtype, jnp.floating))
    assert moments == 2 * bench.count(t1)


def test_abstract_batch_is_what_the_losses_read(model):
    """Tracing only (eval_shape): each stage's loss accepts the bench's abstract batch."""
    params = model.abstract_params()
    losses = bench.make_loss_fns(model)
    rng = jax.random.key(0)
    for stage in ("stage1", "stage2"):
        batch = bench.abstract_batch(model.config, 2, stage)
        loss, _ = jax.eval_shape(losses[stage], params, rng, batch)
        assert loss.shape == () and loss.dtype == jnp.float32


def test_memory_of_is_argument_plus_output_plus_temp_minus_alias():
    x = jax.ShapeDtypeStruct((256, 256), jnp.float32)

    def f(a, b):  # elementwise: the donated buffer of `a` takes the result in place
        return a * 2.0 + b

    kept = bench.memory_of(jax.jit(f).lower(x, x).compile())
    donated = bench.memory_of(jax.jit(f, donate_argnums=(0,)).lower(x, x).compile())
    for m in (kept, donated):
        assert m["bytes_per_device"] == m["argument"] + m["output"] + m["temp"] - m["alias"]
        assert m["argument"] == 2 * 256 * 256 * 4 and m["output"] == 256 * 256 * 4
    assert kept["alias"] == 0 and donated["alias"] == 256 * 256 * 4
    assert donated["bytes_per_device"] == kept["bytes_per_device"] - 256 * 256 * 4


@pytest.mark.slow
def test_bench_writes_both_keys_on_two_devices(tmp_path):
    """The script end to end at `dummy` size on 2 simulated devices (minutes of compiling on 2 cores)."""
    out = tmp_path / "memory.json"
    res = subprocess.run([sys.executable, str(ROOT / "bench" / "memory.py"), "--preset", "dummy", "--devices", "2",
                          "--batch", "4", "--out", str(out)], capture_output=True, text=True, timeout=1800)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["devices"] == 2 and r["mesh"] == {"batch": 1, "fsdp": 2}
    for stage in ("stage1", "stage2"):
        s = r[stage]
        assert r[f"{stage}_bytes_per_device"] == s["bytes_per_device"] > 0
        assert s["bytes_per_device"] == s["argument_bytes"] + s["output_bytes"] + s["temp_bytes"] - s["alias_bytes"]
        assert s["alias_bytes"] > 0 and s["optimizer_state_is_two_moments"]
