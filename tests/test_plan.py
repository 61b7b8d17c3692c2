"""`psr plan` (psr_train.plan, psr_train.targets): the same program as `psr train`, from shapes only.

    cpu:8     psr train stage1 (1 step, mesh batch=2,fsdp=4) and psr plan stage1 of the same flags, one
              subprocess of 8 simulated devices: the plan's memory analysis and lowered program are the run's
    no fit    the small setup's plan on 1 device against a 1 MiB device: one line naming the largest
              buffer, exit 2, the JSON still written
    --pi05    a checkpoint whose shapes are not the config's: one line, exit 2 (metadata only)
    targets   target strings, TPU slice shapes, the FLOP count of a scanned program

Deviceless GPU / TPU compiles need the `cuda12` / `tpu` extras, which the tests never need; those plans are
measured in docs/clusters.md.
"""

from __future__ import annotations

import importlib.util
import json

import jax
import jax.numpy as jnp
import pytest
from psr_eval.programs import cli
from psr_train import plan as plan_lib
from psr_train import targets
from test_train import _finish, argv, psr_subprocess

from openpi_bridge.errors import ConfigError


def plan_argv(setup, stage: str, target: str, out, *extra: str) -> list[str]:
    """`psr plan` with the flags of test_train.argv's run (its --set list), minus the data and the run dir."""
    a = ["plan", stage, "--preset", "sim_tiny", "--target", target, "--json", str(out), *extra]
    for s in setup["sets"]:
        a += ["--set", s]
    return a


def test_plan_on_cpu8_is_the_memory_analysis_of_the_step_psr_train_compiles(small_training, tmp_path):
    setup = small_training
    run_dir, plan_json = tmp_path / "run", tmp_path / "plan.json"
    mesh = ("--mesh", "batch=2,fsdp=4")
    _finish(psr_subprocess(argv(setup, "stage1", run_dir, "--steps", "1", *mesh),
                           plan_argv(setup, "stage1", "cpu:8", plan_json, *mesh, "--pi05", str(setup["pi05"])),
                           devices=8))
    trained = json.loads((run_dir / "result.json").read_text())["step_program"]
    planned = json.loads(plan_json.read_text())
    assert planned["program_sha256"] == trained["program_sha256"]  # the same lowered program
    m, b = trained["memory"], planned["bytes_per_device"]
    assert (b["arguments"], b["outputs"], b["temporaries"], b["alias"], b["generated_code"], b["total"], b["peak"]) == \
        (m["argument"], m["output"], m["temp"], m["alias"], m["generated_code"], m["bytes_per_device"], m["peak"])
    assert b["arguments"] > 0 and b["temporaries"] > 0
    assert planned["mesh"] == {"batch": 2, "fsdp": 4} and planned["devices"] == 8
    result = json.loads((run_dir / "result.json").read_text())
    assert planned["params_trainable"] == result["num_params"]["psr_encoder"] + result["num_params"]["psr_decoder"]
    assert planned["params_frozen"] > 0 and planned["windows_per_step"] == 8
    assert planned["flops_per_step"] > 0 and planned["flops_exact"] and planned["step_s_at_40pct"] is None
    assert len(planned["largest_arrays"]) == 10
    sizes = [r["bytes_per_device"] for r in planned["largest_arrays"]]
    assert sizes == sorted(sizes, reverse=True)


def test_a_plan_that_does_not_fit_is_one_line_and_exit_2(small_training, tmp_path, capsys, monkeypatch):
    """The small setup's Stage-2 plan on this process's one CPU device, checked against a 1 MiB device."""
    monkeypatch.setattr(targets.Target, "memory_bytes", property(lambda self: 2**20))
    out = tmp_path / "plan.json"
    assert cli.main(plan_argv(small_training, "stage2", "cpu:1", out, "--method", "pi05")) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    res = json.loads(out.read_text())
    # stderr: the compile's progress lines, then the error as one line (no traceback)
    errors = [line for line in err if line.startswith("psr plan stage2: does not fit")]
    assert errors == [err[-1]] and "Traceback" not in captured.err, err
    assert err[-1].startswith("psr plan stage2: does not fit cpu:1: peak ")
    assert "fits: NO" in captured.out  # the plan itself is still printed (and written)
    assert res["fits"] is False and res["bytes_per_device"]["peak"] > 2**20
    big = res["largest_arrays"][0]
    assert f"largest buffer {big['path']} {big['dtype']}{big['shape']}" in err[-1]


def test_a_pi05_checkpoint_of_other_shapes_is_one_line_and_exit_2(small_training, tmp_path, capsys):
    """--pi05 is checked by its metadata: the small setup's checkpoint against sim_tiny's own pi0.5 (no --set)."""
    a = ["plan", "stage1", "--preset", "sim_tiny", "--target", "cpu:1", "--pi05", str(small_training["pi05"]),
         "--json", str(tmp_path / "p.json")]
    assert cli.main(a) == 2
    captured = capsys.readouterr()
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith(f"psr plan stage1: --pi05 {small_training['pi05']}: ") and "parameters differ" in last
    assert "Traceback" not in captured.err and not (tmp_path / "p.json").exists()


def test_targets_parse_and_tpu_slices_have_cloud_tpu_shapes():
    t = targets.parse_target("gpu:h100x16")
    assert (t.platform, t.chip, t.count, t.hosts, t.memory_bytes) == ("gpu", "h100", 16, 2, 80 * 2**30)
    assert targets.parse_target("tpu:v5e-16").hosts == 4 and targets.parse_target("cpu:8").memory_bytes is None
    assert targets.tpu_shape("v5e", 16) == (4, 4) and targets.tpu_shape("v5e", 8) == (2, 4)
    assert targets.tpu_shape("v4", 4) == (2, 2, 1) and targets.tpu_shape("v5p", 16) == (2, 2, 4)
    for bad in ("gpu:a100x8", "tpu:v5e-12", "gpu:h100x12", "cpu:0", "tpu:v6-8"):
        with pytest.raises(targets.TargetError):
            targets.parse_target(bad)
    with pytest.raises(ConfigError):  # a plan's --set goes through psr train's config resolution
        plan_lib.config_of(cli.build_parser().parse_args(["plan", "stage1", "--target", "cpu:1", "--set", "psr.widht=4"]))


def test_flops_count_every_scanned_layer_and_the_backward_pass():
    """XLA's cost analysis counts a loop body once; the plan's count multiplies it by the trip count."""
    def f(x, w):
        return jax.lax.scan(lambda c, wi: (jnp.tanh(c @ wi), None), x, w)[0].sum()

    x, w = jax.ShapeDtypeStruct((64, 256), jnp.float32), jax.ShapeDtypeStruct((10, 256, 256), jnp.float32)
    fwd, exact = plan_lib.jaxpr_flops(jax.make_jaxpr(f)(x, w).jaxpr)
    assert exact and fwd == 10 * 2 * 64 * 256 * 256
    grad, _ = plan_lib.jaxpr_flops(jax.make_jaxpr(jax.grad(f, argnums=(0, 1)))(x, w).jaxpr)
    assert grad == 3 * fwd  # forward, and the two matmuls of each layer's backward


_HAS = {"gpu": importlib.util.find_spec("jax_plugins") is not None
        and importlib.util.find_spec("jax_plugins.xla_cuda12") is not None,
        "tpu": importlib.util.find_spec("libtpu") is not None}


@pytest.mark.parametrize(("target", "needs"), [("gpu:h100x8", "needs JAX's CUDA plugin"), ("tpu:v5e-16", "needs libtpu")])
def test_an_accelerator_target_without_its_compiler_is_one_line_and_exit_2(target, needs, tmp_path, capsys):
    if _HAS[target[:3]]:
        pytest.skip(f"the {target[:3]} compiler is installed here: the target compiles")
    assert cli.main(["plan", "stage2", "--target", target, "--json", str(tmp_path / "p.json")]) == 2
    captured = capsys.readouterr()
    last = captured.err.strip().splitlines()[-1]
    assert last.startswith(f"psr plan stage2: --target {target}") and needs in last, last
    assert "Traceback" not in captured.err and not (tmp_path / "p.json").exists()
