"""`psr train stage2 --method`, the policies of every method, `psr eval stage1` and `psr eval actions`.

Real CLI runs on the small setup of test_train.py (a `psr sim generate` dataset of 4 episodes at 32 px,
a small random pi0.5 saved as an openpi checkpoint), made once per module:

    forcevla   stage2 --method forcevla, 2 steps (no --init)      policy, metrics rows with expert loads
    pi05       stage2 --method pi05, 2 steps                      policy of plain pi0.5
    stage1     stage1, 2 steps                                    psr eval stage1's run
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from psr_eval.programs import cli
from test_train import SMALL_PI05

STEPS = 2


@pytest.fixture(scope="module")
def env(small_training):
    """test_train.py's small setup (conftest's, made once per session)."""
    return small_training


def train_argv(env, stage: str, out: pathlib.Path, *extra: str) -> list[str]:
    a = ["train", stage, "--preset", "sim_tiny", "--data", str(env["data"]), "--pi05", str(env["pi05"]),
         "--out", str(out), "--steps", str(STEPS), "--eval-every", "0", "--save-every", "0"]
    for s in env["sets"]:
        a += ["--set", s]
    return a + list(extra)


@pytest.fixture(scope="module")
def runs(env, small_stage1_run):
    root = env["root"]
    out = {}
    for method in ("forcevla", "pi05"):
        out[method] = root / f"run_{method}"
        assert cli.main(train_argv(env, "stage2", out[method], "--method", method)) == 0
    out["stage1"] = small_stage1_run  # test_train.py's 1-device Stage-1 run (conftest's, made once per session)
    return out


def _rows(run: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


@pytest.mark.parametrize("method", ["forcevla", "pi05"])
def test_baseline_stage2_leaves_a_policy_of_its_method(env, runs, method):
    from psr_train.policy import load_policy

    run = runs[method]
    manifest = json.loads((run / "policy" / "policy.json").read_text())
    assert manifest["method"] == method
    result = json.loads((run / "result.json").read_text())
    assert result["method"] == method and result["steps"] == STEPS
    n = result["num_params"]
    assert set(n) == ({"pi05", "total"} | ({"forcevla"} if method == "forcevla" else set()))
    assert n["total"] == sum(v for k, v in n.items() if k != "total") and n["pi05"] > 0
    assert json.loads((run / "config.json").read_text())["method"] == method

    policy = load_policy(run / "policy")
    assert policy.name == method and type(policy.model).__name__ == {"forcevla": "ForceVLA", "pi05": "Pi05Method"}[method]
    ep = env["ds"].episode("heldout", 0)
    policy.reset()
    a = policy.infer(ep.observation_at(0))["actions"]
    assert a.shape == (SMALL_PI05.action_horizon, ep.action.shape[1]) and np.isfinite(a).all()


def test_forcevla_metrics_rows_carry_its_expert_loads(runs):
    rows = [r for r in _rows(runs["forcevla"]) if "loss" in r]
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    for r in rows:
        load = r["forcevla/moe/expert_load"]
        assert len(load) == 4 and abs(sum(load) - 1.0) < 1e-5  # ForceVLA's 4 experts, top-1: loads sum to 1
        assert 0.0 <= r["forcevla/moe/dropped_fraction"] <= 1.0
        assert "forcevla/moe/router_entropy" not in r  # only loads and dropped fractions are logged
        assert r["flow_mse"] == pytest.approx(r["loss"])  # ForceVLA's loss is flow matching alone
    assert not any(k.startswith("forcevla") for r in _rows(runs["pi05"]) for k in r)


def _hand_count(ds, split: str, stride: int, horizon: int) -> tuple[int, int]:
    """(windows, valid elements): windows at t = 0, S, 2S, ..., each counting its chunk steps inside the
    episode times the action dimensions."""
    windows = count = 0
    for i in range(len(ds.entries(split))):
        ep = ds.episode(split, i)
        steps, dims = ep.action.shape
        for t in range(0, steps, stride):
            windows += 1
            count += min(horizon, steps - t) * dims
    return windows, count


def test_eval_actions_is_repeatable_and_counts_every_valid_element_once(env, runs, tmp_path):
    policy = runs["forcevla"] / "policy"
    args = ["eval", "actions", "--policy", str(policy), "--data", str(env["data"]), "--stride", "3", "--seed", "1"]
    assert cli.main([*args, "--out", str(tmp_path / "a.json")]) == 0
    assert cli.main([*args, "--out", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert a == b
    assert set(a) == {"policy", "method", "data", "split", "episodes", "windows", "stride", "seed", "num_steps",
                      "mse", "l1", "count", "zero_action", "hold_state", "raw", "delta_action_mask", "action_space"}
    windows, count = _hand_count(env["ds"], "heldout", 3, SMALL_PI05.action_horizon)
    assert (a["method"], a["split"], a["stride"], a["seed"], a["episodes"]) == ("forcevla", "heldout", 3, 1, 1)
    assert a["windows"] == windows and a["count"] == count == a["zero_action"]["count"]
    assert np.isfinite(a["mse"]) and a["mse"] >= 0 and a["l1"] > 0 and a["zero_action"]["mse"] > 0
    # Raw units: quantile normalization is affine per channel (raw = (x + 1) / 2 (q99 - q01 + 1e-6) + q01), so
    # the normalized MSE over the J action channels is the mean of (raw rmse / half-range)^2 over channels.
    from psr_train.policy import load_policy, read_policy_manifest

    # A delta-action policy (the sim data's default) adds the same joint state to prediction and target, so
    # the identity holds with the stats its actions are normalized with (the delta stats on the arm joints).
    loaded = load_policy(policy)
    assert a["delta_action_mask"] == read_policy_manifest(policy)["delta_action_mask"] == ([True] * 6 + [False]) * 2
    stats = loaded.action_stats
    half = (np.asarray(stats.q99, np.float64) - np.asarray(stats.q01, np.float64) + 1e-6) / 2
    for ref in (a, a["zero_action"], a["hold_state"]):  # the model and both references, on the same elements
        rmse = np.asarray(ref["raw"]["rmse"])
        assert rmse.shape == half.shape and ref["raw"]["count"] * len(rmse) == a["count"] == ref["count"]
        mse = ref["mse"] if ref is not a else a["mse"]
        assert np.mean((rmse / half) ** 2) == pytest.approx(mse, rel=1e-4)


def test_eval_stage1_writes_the_three_targets_and_plots(env, runs, tmp_path):
    out = tmp_path / "s1"
    assert cli.main(["eval", "stage1", "--run", str(runs["stage1"]), "--data", str(env["data"]), "--batches", "2",
                     "--out", str(out)]) == 0
    report = json.loads((out / "stage1.json").read_text())
    assert set(report) == {"run", "data", "split", "windows", "targets", "ridge", "plots"}
    assert report["split"] == "heldout" and report["windows"] == 16  # 2 batches of the preset's 8
    assert set(report["targets"]) == {"ft", "effort", "displacement"}
    for row in report["targets"].values():
        assert set(row) == {"mse", "persistence_mse", "relative_reduction", "count", "ridge_mse",
                            "ridge_relative_reduction"}
        assert row["count"] > 0 and row["mse"] >= 0 and row["persistence_mse"] >= 0 and row["ridge_mse"] >= 0
        assert row["relative_reduction"] == pytest.approx(1 - row["mse"] / row["persistence_mse"])
        assert row["ridge_relative_reduction"] == pytest.approx(1 - row["ridge_mse"] / row["persistence_mse"])
    # The ridge reference: fitted on the 3 training episodes (the last one chooses lambda), never the held-out one.
    fit = report["ridge"]["tasks"]["plug_insertion"]
    assert fit["chosen_by"] == "validation" and fit["validation_episodes"] == 1
    assert set(fit["lambda"]) == {"ft", "effort", "displacement"}
    assert all(lam in report["ridge"]["lambdas"] for lam in fit["lambda"].values())
    p = json.loads((runs["stage1"] / "config.json").read_text())["psr"]["horizon"]
    complete = [e["num_steps"] - p for e in env["ds"].entries("train")]  # windows with t + p <= T - 1
    assert fit["fit_windows"] == sum(complete) and fit["validation_windows"] == complete[-1]
    assert report["plots"] and all((out / p).is_file() and (out / p).read_bytes()[:4] == b"\x89PNG"
                                   for p in report["plots"])
    assert {p.split("_")[-1] for p in report["plots"]} == {"ft.png", "effort.png"}


def _one_line(capsys, argv: list[str], *needles: str) -> str:
    capsys.readouterr()
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) >= 1, err
    for n in needles:
        assert n in lines[-1], lines[-1]
    return lines[-1]


def test_expected_failures_are_one_line_exit_2(env, runs, tmp_path, capsys):
    from psr_jax.data.rlds import write_dataset
    from psr_jax.data.synthetic import synthetic_episode

    data, policy = str(env["data"]), str(runs["forcevla"] / "policy")
    out = str(tmp_path / "x.json")
    _one_line(capsys, ["eval", "actions", "--policy", str(tmp_path / "nope"), "--data", data, "--out", out],
              "no such directory")
    _one_line(capsys, ["eval", "actions", "--policy", str(runs["forcevla"]), "--data", data, "--out", out],
              "policy.json")
    _one_line(capsys, ["eval", "actions", "--policy", policy, "--data", str(tmp_path / "nope"), "--out", out],
              "no such directory")
    train_only = write_dataset(tmp_path / "train_only", [synthetic_episode("plug_insertion", s, 30, joint_dim=14)
                                                         for s in range(2)], name="train_only", heldout_fraction=0.0)
    _one_line(capsys, ["eval", "actions", "--policy", policy, "--data", str(train_only), "--out", out], "'heldout'")
    _one_line(capsys, ["eval", "stage1", "--run", str(runs["forcevla"]), "--data", data, "--out", str(tmp_path / "s")],
              "stage2 run")
    _one_line(capsys, ["eval", "stage1", "--run", str(tmp_path), "--data", data, "--out", str(tmp_path / "s")],
              "not a run directory")
    assert not (tmp_path / "x.json").exists() and not (tmp_path / "s").exists()
    # psr train: a Stage-1 run for a method without a PSR encoder, a method name typo
    _one_line(capsys, train_argv(env, "stage2", tmp_path / "r1", "--method", "forcevla", "--init", str(runs["stage1"])),
              "forcevla", "no PSR encoder")
    _one_line(capsys, train_argv(env, "stage2", tmp_path / "r2", "--method", "forcvla"), "forcvla",
              "Did you mean 'forcevla'")
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()
    # resuming a run with another method is the usual config mismatch
    before = (runs["forcevla"] / "config.json").read_text()
    _one_line(capsys, train_argv(env, "stage2", runs["forcevla"], "--method", "pi05"),
              "method: 'forcevla' (checkpoint) != 'pi05' (now)")
    assert (runs["forcevla"] / "config.json").read_text() == before
