"""`psr train stage2` (psr_train.run) on test_train.py's small setup: exact resume with a parameter EMA, 2
simulated devices against 1, the bfloat16 policy.

A file of its own so that the two xdist workers (`--dist loadfile`) share test_train.py's end-to-end runs
(the default suite's longest file before the split). Every run here is Stage 2 with optimizer.ema_decay=0.8
on the same shapes, so the 1-device runs compile one step (the persistent compilation cache serves the rest),
and their fresh parameters are the program that Stage 1 of the same config compiled (psr_train.run).

    1 device      stage2 5 steps (--init none, EMA)           the reference, in this process
    1 device      the same stopped after 3 steps, resumed
    2 devices     the same, fsdp=2                              one subprocess
    1 device      the same with policy.dtype=bfloat16, then the finished run rewritten in float32
"""

from __future__ import annotations

import json
import pathlib

import jax
import numpy as np
import pytest
from psr_eval.programs import cli
from test_train import STEPS, _finish, argv, losses, psr_subprocess

EMA = ("--set", "optimizer.ema_decay=0.8")


@pytest.fixture(scope="module")
def setup(small_training):
    """test_train.py's small setup (conftest's, made once per session)."""
    return small_training


@pytest.fixture(scope="module")
def runs_s2_ema(setup):
    """Stage 2 on 1 device (this process) with a parameter EMA: the reference of the fast Stage-2 tests."""
    out = setup["root"] / "s2_ema"
    assert cli.main(argv(setup, "stage2", out, *EMA)) == 0
    return out


def _policy_params(run: pathlib.Path) -> dict:
    from openpi_bridge.checkpoint import load_params

    return load_params(run / "policy" / "params")


def test_stage2_resume_is_exact_restores_the_ema_and_reads_pi05_once(setup, runs_s2_ema, monkeypatch):
    """Stage 2 (EMA on) stopped after 3 steps and rerun to 5: the same losses and the same served (EMA)
    parameters as the uninterrupted run; the checkpoint holds the EMA; the rerun restores pi0.5 from its
    checkpoint without reading the base pi0.5 checkpoint (Stage 2 trains all of it)."""
    import orbax.checkpoint as ocp

    from openpi_bridge import checkpoint as ck

    out = setup["root"] / "s2_resumed"
    a = argv(setup, "stage2", out, *EMA)
    reads = []
    real = ck.load_params
    monkeypatch.setattr(ck, "load_params", lambda path, *x, **k: (reads.append(str(path)), real(path, *x, **k))[1])
    assert cli.main(a + ["--steps", "3"]) == 0
    assert reads == [str(setup["pi05"])]  # a fresh run reads the base pi0.5 once
    reads.clear()
    assert cli.main(a) == 0
    assert str(setup["pi05"]) not in reads, reads  # the resumed one restores it from its checkpoint
    assert losses(out) == losses(runs_s2_ema)
    served, ref = _policy_params(out), _policy_params(runs_s2_ema)
    jax.tree.map(np.testing.assert_array_equal, served, ref)
    # The policy serves the EMA, not the last parameters: the EMA of 5 steps differs from the raw parameters.
    state = ocp.CheckpointManager(out / "checkpoints").restore(5)["state"]
    assert set(state["ema"]) == set(state["trainable"]) and "PaliGemma" in state["ema"]
    np.testing.assert_array_equal(np.asarray(state["ema"]["action_out_proj"]["kernel"]),
                                  served["action_out_proj"]["kernel"])
    assert not np.array_equal(np.asarray(state["trainable"]["action_out_proj"]["kernel"]),
                              served["action_out_proj"]["kernel"])


def test_stage2_on_two_devices_equals_one_device(setup, runs_s2_ema):
    """Stage 2 (EMA on) on 2 simulated CPU devices (fsdp=2, a subprocess) gives the 1-device run's losses
    and policy within 1e-5."""
    out = setup["root"] / "s2_two_devices"
    _finish(psr_subprocess(argv(setup, "stage2", out, *EMA), devices=2))
    np.testing.assert_allclose(losses(out), losses(runs_s2_ema), rtol=1e-5)
    report = json.loads((out / "result.json").read_text())["sharding"]
    assert (report["batch"], report["fsdp"]) == (1, 2) and report["fsdp_sharded_leaves"] > 10, report
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6), _policy_params(out),
                 _policy_params(runs_s2_ema))


def test_stage2_writes_a_bfloat16_policy_and_a_finished_run_rewrites_it(setup, tmp_path, capsys):
    """`--set policy.dtype=bfloat16`: policy/ holds bfloat16 parameters and loads in bfloat16; rerunning the
    finished run with policy.dtype=float32 (a field that may change on resume) rewrites it in float32,
    with the same values to bfloat16 precision, and compiles no train step (it takes none)."""
    from psr_train.policy import load_policy

    from openpi_bridge.checkpoint import flatten_params, read_param_metadata

    out = tmp_path / "s2_bf16"
    # With the EMA of runs_s2_ema: the same compiled train step (the persistent compilation cache serves it);
    # policy/ holds the served (EMA) parameters, the dtype rule is the same. Stage 2 without an EMA is
    # test_eval_methods.py's baselines' (and test_sim_preset.py's slow run of the `sim` preset).
    assert cli.main(argv(setup, "stage2", out, *EMA, "--set", "policy.dtype=bfloat16")) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["policy_dtype"] == "bfloat16"
    assert json.loads((out / "policy" / "policy.json").read_text())["dtype"] == "bfloat16"
    assert {d.name for _, d in read_param_metadata(out / "policy" / "params").values()} == {"bfloat16"}
    bf16 = load_policy(out / "policy")
    assert bf16.dtype == "bfloat16" and bf16.model.config.pi05.dtype == "bfloat16"
    capsys.readouterr()
    assert cli.main(argv(setup, "stage2", out, *EMA, "--set", "policy.dtype=float32")) == 0
    assert len(losses(out)) == STEPS  # resumed at its last step: nothing trained again
    err = capsys.readouterr().err
    assert "resumed from" in err and "compiling the Stage-2 step" not in err, err[-2000:]
    f32 = load_policy(out / "policy")
    assert f32.dtype == "float32" and f32.model.config.pi05.dtype == "float32"
    lo, hi = flatten_params(bf16.params), flatten_params(f32.params)
    assert sorted(lo) == sorted(hi)
    for path, x in hi.items():
        np.testing.assert_array_equal(np.asarray(x).astype(lo[path].dtype), np.asarray(lo[path]), err_msg=path)


