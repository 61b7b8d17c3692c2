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
    assert set(r["variants"]) == {"default", "bf16"} and "serve" not in r["variants"]["default"]  # D = 1 only
    for stage in ("stage1", "stage2"):
        s = r["variants"]["default"][stage]
        assert r[f"{stage}_bytes_per_device"] == s["bytes_per_device"] > 0
        assert r[f"{stage}_bytes_per_device_bf16"] == r["variants"]["bf16"][stage]["bytes_per_device"] > 0
        assert s["bytes_per_device"] == s["argument_bytes"] + s["output_bytes"] + s["temp_bytes"] - s["alias_bytes"]
        assert s["alias_bytes"] > 0 and s["optimizer_state_is_two_moments"]


# A made-up optimized-HLO fragment: p0 (bf16[4,8]) is copied to f32 twice (a pure-convert fusion and a bare
# convert: 2 x 4*8*4 bytes); p1 is converted only after a slice (not a whole parameter), p2 is already f32,
# and the multiply fusion is not a pure convert: none of those count.
_HLO = """HloModule jit_f, entry_computation_layout={(bf16[4,8]{1,0}, bf16[4,8]{1,0}, f32[4,8]{1,0})->f32[4,8]{1,0}}

%wrapped_convert_computation (param_0: bf16[4,8]) -> f32[4,8] {
  %param_0 = bf16[4,8]{1,0} parameter(0)
  ROOT %convert.1 = f32[4,8]{1,0} convert(%param_0)
}

%fused_multiply (param_0.1: bf16[4,8]) -> f32[4,8] {
  %param_0.1 = bf16[4,8]{1,0} parameter(0)
  %convert.2 = f32[4,8]{1,0} convert(%param_0.1)
  ROOT %multiply.1 = f32[4,8]{1,0} multiply(%convert.2, %convert.2)
}

ENTRY %main (p0: bf16[4,8], p1: bf16[4,8], p2: f32[4,8]) -> f32[4,8] {
  %p0 = bf16[4,8]{1,0} parameter(0), metadata={op_name="w"}
  %p1 = bf16[4,8]{1,0} parameter(1)
  %p2 = f32[4,8]{1,0} parameter(2)
  %wrapped_convert = f32[4,8]{1,0} fusion(%p0), kind=kLoop, calls=%wrapped_convert_computation
  %convert.3 = f32[4,8]{1,0} convert(%p0)
  %slice.1 = bf16[2,8]{1,0} slice(%p1), slice={[0:2], [0:8]}
  %convert.4 = f32[2,8]{1,0} convert(%slice.1)
  %fusion.1 = f32[4,8]{1,0} fusion(%p1), kind=kLoop, calls=%fused_multiply
  %add.1 = f32[4,8]{1,0} add(%wrapped_convert, %convert.3)
  ROOT %add.2 = f32[4,8]{1,0} add(%add.1, %p2)
}
"""


def test_f32_param_copy_bytes_counts_whole_parameter_converts_only():
    assert bench.f32_param_copy_bytes(_HLO) == 2 * 4 * 8 * 4
    assert bench.f32_param_copy_bytes(_HLO.replace("bf16[4,8]{1,0} parameter(0)", "f32[4,8]{1,0} parameter(0)")) == 0


def test_cpu_compiler_copies_scanned_bf16_weights_to_float32():
    """The CPU artifact the serve rows report: a layer scan over stacked bf16 weights inside a loop (as the
    flow steps run pi0.5's layers) compiles, on XLA's CPU compiler, to a float32 copy of the whole stack
    (4 x 64 x 64 x 4 bytes) hoisted out of the loops; with float32 weights there is no copy."""

    def f(w, x):
        def layer(h, wi):
            return jnp.tanh(h @ wi), None

        return jax.lax.fori_loop(0, 3, lambda _, h: jax.lax.scan(layer, h, w)[0], x)

    x = jax.ShapeDtypeStruct((8, 64), jnp.bfloat16)
    w16 = jax.ShapeDtypeStruct((4, 64, 64), jnp.bfloat16)
    bf16 = jax.jit(f).lower(w16, x).compile()
    assert bench.f32_param_copy_bytes(bf16.as_text()) == 4 * 64 * 64 * 4
    assert bench.memory_of(bf16)["temp"] >= 4 * 64 * 64 * 4
    f32 = jax.jit(f).lower(jax.ShapeDtypeStruct((4, 64, 64), jnp.float32), x.update(dtype=jnp.float32)).compile()
    assert bench.f32_param_copy_bytes(f32.as_text()) == 0


_HAS_CUDA_PLUGIN = importlib.util.find_spec("jax_plugins") is not None and \
    importlib.util.find_spec("jax_plugins.xla_cuda12") is not None


@pytest.mark.skipif(_HAS_CUDA_PLUGIN, reason="JAX's CUDA plugin is installed: the gpu target works here")
def test_gpu_target_without_the_cuda_plugin_is_one_line_and_exit_2(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "bench" / "memory.py"), "--preset", "dummy", "--stages", "serve",
                          "--targets", "cpu,gpu", "--out", str(tmp_path / "m.json")],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 2, res.stderr[-3000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bench/memory.py: --targets gpu needs JAX's CUDA plugin")
    assert not (tmp_path / "m.json").exists()


@pytest.mark.skipif(not _HAS_CUDA_PLUGIN, reason="needs JAX's CUDA plugin (pip install jax-cuda12-plugin[with-cuda])")
def test_serve_program_compiles_for_a_deviceless_h100(tmp_path):
    """`--targets cpu,gpu` at `dummy` size, serving: both compilers' rows and keys; the GPU program holds the
    same bf16 arguments and has no float32 copies of them (its temporaries are below the CPU's)."""
    out = tmp_path / "m.json"
    res = subprocess.run([sys.executable, str(ROOT / "bench" / "memory.py"), "--preset", "dummy", "--stages", "serve",
                          "--variants", "bf16", "--targets", "cpu,gpu", "--out", str(out)],
                         capture_output=True, text=True, timeout=1200)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())
    cpu, gpu = r["variants"]["bf16"]["serve"], r["variants"]["bf16"]["serve_gpu"]
    assert r["serve_bytes_dummy_bf16"] == cpu["bytes_per_device"] and r["serve_bytes_dummy_bf16_gpu"] == gpu["bytes_per_device"]
    assert gpu["compiler"] == "gpu (NVIDIA H100 80GB HBM3, deviceless)" and cpu["compiler"] == "cpu"
    assert gpu["argument_bytes"] == cpu["argument_bytes"] and "f32_param_copy_bytes" not in gpu
    assert cpu["f32_param_copy_bytes"] > 0 and gpu["temp_bytes"] < cpu["temp_bytes"]
