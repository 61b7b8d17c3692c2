"""`psr parity` on the public openpi fixture: every pi0.5 output, float32 and bf16 checkpoints."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest
from psr_eval import cli

from openpi_bridge import parity

FIXTURE = pathlib.Path(__file__).resolve().parent / "fixtures" / "openpi_pi05_tiny_a"


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """One `psr parity FIXTURE --json FILE` run (one compile) shared by the tests below."""
    out = tmp_path_factory.mktemp("parity") / "parity.json"
    code = cli.main(["parity", str(FIXTURE), "--json", str(out)])
    return code, json.loads(out.read_text())


def test_exit_code_and_json_layout(cli_run):
    code, report = cli_run
    assert code == 0
    assert report["passed"] is True
    assert set(report) >= {"outputs", "worst_rel", "passed"}
    for row in report["outputs"].values():
        assert set(row) == {"max_abs", "max_rel"}
    assert report["worst_rel"] == max(r["max_rel"] for r in report["outputs"].values())


def test_every_reference_output_is_checked(cli_run):
    _, report = cli_run
    with np.load(FIXTURE / "reference.npz") as npz:
        names = set(npz.files)
    inputs = {"x_t", "time", "noise", "actions", "loss_explicit/noise"}
    expected = {n for n in names if not n.startswith(("obs/", "init_params/")) and n not in inputs}
    assert expected == set(report["outputs"])
    assert len([n for n in expected if n.startswith(parity.GRAD_PREFIX)]) == 51


def test_float32_outputs_within_1e5(cli_run):
    _, report = cli_run
    rows = report["outputs"]
    for name in ("embed_prefix/tokens", "prefix_kv_cache/k", "prefix_kv_cache/v", "v_t", "sample_actions",
                 "sample_actions_num_steps_1", "loss", "loss_explicit/loss", "loss_explicit/loss_mean"):
        assert rows[name]["max_rel"] <= 1e-5, (name, rows[name])
    # Masks, positions and the PRNG draws of compute_loss(key(7)) are exact.
    for name in ("embed_prefix/input_mask", "embed_prefix/ar_mask", "joint/attn_mask", "joint/positions",
                 "loss_internal/noise", "loss_internal/time"):
        assert rows[name]["max_abs"] == 0.0, (name, rows[name])
    worst_non_grad = max(r["max_rel"] for n, r in rows.items() if not n.startswith(parity.GRAD_PREFIX))
    assert worst_non_grad <= 1e-5


def test_gradients_within_1e4(cli_run):
    _, report = cli_run
    grads = {n: r for n, r in report["outputs"].items() if n.startswith(parity.GRAD_PREFIX)}
    assert grads and max(r["max_rel"] for r in grads.values()) <= 1e-4


def test_bf16_checkpoint_outputs_within_1e5(cli_run):
    _, report = cli_run
    for name in ("bf16params/v_t", "bf16params/sample_actions"):
        assert report["outputs"][name]["max_rel"] <= 1e-5


def test_compare_scores_mismatches():
    ref = np.array([[1.0, -2.0], [0.5, 4.0]], np.float32)
    row = parity.compare("x", ref + np.array([[0, 0], [0, 0.004]], np.float32), ref, 1e-5)
    assert math.isclose(row.max_abs, 0.004, rel_tol=1e-4) and math.isclose(row.max_rel, 0.001, rel_tol=1e-4)
    assert not row.passed
    assert not parity.compare("m", np.array([True, False]), np.array([True, True]), 1e-5).passed
    assert parity.compare("s", np.zeros(3), np.zeros(4), 1e-5).max_rel == math.inf
    # A round-off-level gradient leaf is judged against the whole gradient's scale.
    tiny = np.array([4e-10, -1e-10], np.float32)
    assert parity.compare("g", tiny * 2, tiny, 1e-4, group_scale=0.2).passed
    assert not parity.compare("g", tiny * 2, tiny, 1e-4).passed


def test_not_a_fixture_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        parity.run_parity(tmp_path)
