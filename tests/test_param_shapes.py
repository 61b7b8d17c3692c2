"""The full-size pi0.5 parameter tree equals openpi's, path for path and shape for shape (no allocation)."""

from __future__ import annotations

import json
import pathlib

import jax
import pytest
from psr_eval.programs import cli

from openpi_bridge.checkpoint import flatten_params
from openpi_bridge.config import pi05_preset
from openpi_bridge.pi05 import Pi05, param_groups
from psr_jax import params_cli

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures"
# The fixture's group names (openpi side) -> ours.
_GROUPS = {
    "siglip (PaliGemma/img)": "siglip",
    "embedder": "embedder",
    "paligemma gemma (llm, no suffix, excl. embedder)": "paligemma",
    "action_expert (llm *_1)": "action_expert",
    "pi0 heads (action_in_proj)": "action_in_proj",
    "pi0 heads (action_out_proj)": "action_out_proj",
    "pi0 heads (time_mlp_in)": "time_mlp_in",
    "pi0 heads (time_mlp_out)": "time_mlp_out",
}


@pytest.fixture(scope="module")
def reference():
    return json.loads((FIXTURES / "pi05_base.json").read_text())


@pytest.fixture(scope="module")
def abstract():
    return Pi05(pi05_preset("pi05_base")).abstract_params()


def test_tree_equals_openpi_path_for_path(reference, abstract):
    ours = {p: (tuple(x.shape), str(x.dtype)) for p, x in flatten_params(abstract).items()}
    theirs = {r["path"]: (tuple(r["shape"]), r["dtype"]) for r in reference["params"]}
    assert sorted(set(ours) - set(theirs)) == [] and sorted(set(theirs) - set(ours)) == []
    mismatched = {p: (ours[p], theirs[p]) for p in ours if ours[p] != theirs[p]}
    assert mismatched == {}
    assert len(ours) == reference["num_leaves"]
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(abstract))


def test_group_counts_match_openpi(reference, abstract):
    counts = {name: params_cli.count(tree) for name, tree in param_groups(abstract).items()}
    expected = {_GROUPS[k]: v for k, v in reference["param_counts_by_group"].items()}
    assert counts == expected
    assert sum(counts.values()) == reference["total_params"]


def test_psr_params_json_is_last_line(capsys, reference):
    assert cli.main(["params", "--preset", "pi05_base", "--json"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    report = json.loads(last)
    assert report["total"] == reference["total_params"] == sum(report["groups"].values())


def test_psr_params_unknown_preset_suggests(capsys):
    assert cli.main(["params", "--preset", "pi05_bse"]) == 2
    assert "Did you mean 'pi05_base'" in capsys.readouterr().err
