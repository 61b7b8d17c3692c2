"""Expected failures of every `psr` command: one line naming the problem, exit status 2, no traceback.

The subprocess cases run the real entry point (`python -m psr_eval.programs.cli`, what the `psr` script calls),
all started at once and none reaching a compile; the in-process cases check the handler itself: real
bugs keep their traceback, and the project's error types are all marked expected.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest
from psr_eval.programs import cli
from psr_train.policy import PolicyFormatError

from openpi_bridge.checkpoint import CheckpointFormatError, CheckpointMismatchError
from openpi_bridge.errors import EXPECTED_ERRORS, ConfigError, ExpectedError, one_line
from openpi_bridge.norm_stats import NormStatsFormatError
from openpi_bridge.parity import FixtureError
from psr_jax.data.episode import EpisodeError
from psr_jax.data.rlds import DatasetError
from psr_jax.sharding import MeshSpecError

CASES = ("parity_missing", "parity_bad_meta", "params_preset", "data_stats_missing", "data_stats_bad",
         "sim_eval_policy", "sim_generate_exists", "sim_snapshot_exists", "demo_fixture")


def _cases(tmp: pathlib.Path) -> dict[str, tuple[list[str], str]]:
    """name -> (argv after `psr`, a piece of the one error line); the line starts with `psr <command>: `."""
    empty = tmp / "empty"
    empty.mkdir()
    fixture = tmp / "fixture"  # all the parts a fixture needs, but meta.json is not JSON
    (fixture / "params").mkdir(parents=True)
    (fixture / "meta.json").write_text("{not json")
    (fixture / "reference.npz").write_bytes(b"")
    dataset = tmp / "dataset"
    dataset.mkdir()
    (dataset / "psr_dataset.json").write_text('{"format": "psr-rlds"}')
    existing = tmp / "existing.txt"
    existing.write_text("x")
    return {
        "parity_missing": (["parity", str(tmp / "nope")], f"{tmp / 'nope'}: not an openpi fixture directory"),
        "parity_bad_meta": (["parity", str(fixture), "--model", "psr_vla"], f"{fixture / 'meta.json'}: not valid JSON"),
        "params_preset": (["params", "--preset", "papr"], "Did you mean 'paper'?"),
        "data_stats_missing": (["data", "stats", str(empty)], f"{empty}: not a dataset directory"),
        "data_stats_bad": (["data", "stats", str(dataset)], "unsupported format 'psr-rlds' version None"),
        "sim_eval_policy": (["sim", "eval", "--task", "plug_insertion", "--policy", str(empty), "--episodes", "1"],
                            f"{empty} is not a policy directory"),
        "sim_generate_exists": (["sim", "generate", "--task", "plug_insertion", "--episodes", "1", "--out", str(empty)],
                                f"{empty} exists"),
        "sim_snapshot_exists": (["sim", "snapshot", "--task", "plug_insertion", "--out", str(existing)], "File exists"),
        "demo_fixture": (["demo", "--fixture", str(tmp / "nope"), "--out", str(tmp / "demo")],
                         f"openpi checkpoint not found at {tmp / 'nope'}"),
    }


def _psr(argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.Popen([sys.executable, "-m", "psr_eval.programs.cli", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cli_errors")
    cases = _cases(tmp)
    assert sorted(cases) == sorted(CASES)
    argvs = {name: argv for name, (argv, _) in cases.items()}
    argvs["debug"] = ["data", "stats", str(tmp / "empty"), "--debug"]
    procs = {name: _psr(argv) for name, argv in argvs.items()}
    out = {name: (p.wait(timeout=300), *p.communicate()) for name, p in procs.items()}
    return cases, out


@pytest.mark.parametrize("name", CASES)
def test_expected_failure_is_one_line_and_exit_2(runs, name):
    cases, out = runs
    argv, expected = cases[name]
    rc, _stdout, stderr = out[name]
    # tqdm progress bars (sim generate) end in carriage returns, not lines; what remains is the error line.
    lines = [ln for ln in stderr.splitlines() if ln.strip() and "\r" not in ln]
    assert rc == 2, stderr
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    command = argv[:2] if argv[0] in ("sim", "data") else argv[:1]
    assert lines[0].startswith(f"psr {' '.join(command)}: "), lines[0]
    assert expected in lines[0], lines[0]


def test_debug_shows_the_traceback(runs):
    _, out = runs
    rc, _, stderr = out["debug"]
    assert rc != 0 and "Traceback" in stderr and "DatasetError" in stderr


def test_a_bug_is_not_an_expected_failure(monkeypatch):
    """A plain ValueError (or KeyError, ...) from inside a command is a bug: it propagates with its traceback."""
    from psr_jax import params_cli

    def broken(preset):
        raise ValueError("an internal bug")

    monkeypatch.setattr(params_cli, "group_counts", broken)
    with pytest.raises(ValueError, match="an internal bug"):
        cli.main(["params"])


def test_expected_error_types_and_one_line():
    for cls in (CheckpointFormatError, CheckpointMismatchError, PolicyFormatError, EpisodeError, DatasetError,
                MeshSpecError, NormStatsFormatError, FixtureError, ConfigError):
        assert issubclass(cls, ExpectedError) and issubclass(cls, ValueError), cls
    for cls in (ValueError, KeyError, TypeError, RuntimeError, AssertionError):
        assert not issubclass(cls, EXPECTED_ERRORS), cls
    assert issubclass(FileNotFoundError, EXPECTED_ERRORS) and issubclass(FileExistsError, EXPECTED_ERRORS)
    err = CheckpointMismatchError("/ckpt", missing=["a/b"], unexpected=[], mismatched=[("c", "f32[2]", "f32[3]")])
    line = one_line(err)
    assert "\n" not in line and line.startswith("checkpoint /ckpt does not match") and "c: expected f32[2]" in line
    long = ConfigError("head\n" + "\n".join(f"line {i}" for i in range(500)))
    assert one_line(long).startswith("head ... (500 more lines; --debug shows all)")
