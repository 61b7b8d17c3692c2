"""`psr data stats DIR`: counts per split/task, channel ranges and the stored q01/q99."""

from __future__ import annotations

import json

import numpy as np
from psr_eval.programs import cli

from openpi_bridge.norm_stats import load_norm_stats
from psr_jax.data.rlds import write_dataset
from psr_jax.data.synthetic import synthetic_episode


def test_stats_json_and_table(tmp_path, capsys):
    eps = [synthetic_episode(task, s, 8 + s) for task in ("plug_insertion", "board_wiping") for s in range(5)]
    write_dataset(tmp_path / "ds", eps, name="x", heldout_fraction=0.2)
    assert cli.main(["data", "stats", str(tmp_path / "ds"), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    # Seed 2 of each task is held out; seeds 0, 2, 4 succeed (synthetic: success = even seed).
    assert s["counts"]["train"]["plug_insertion"] == {"episodes": 4, "successes": 2, "steps": 8 + 9 + 11 + 12}
    assert s["counts"]["heldout"]["board_wiping"] == {"episodes": 1, "successes": 1, "steps": 10}
    ft = s["channels"]["plug_insertion"]["ft"]
    # Range over all 5 episodes: ft[t, c] = seed + 0.01 t + 0.1 c, largest at seed 4, t = 11.
    assert ft["min"][3] == np.float32(0.3) and ft["max"][0] == np.float32(4 + 0.11)
    stored = load_norm_stats(tmp_path / "ds" / "norm_stats" / "plug_insertion")
    assert ft["q01"] == stored["ft"].q01.tolist() and ft["norm_stats_key"] == "ft"
    assert s["channels"]["board_wiping"]["joint_state"]["norm_stats_key"] == "state"
    assert cli.main(["data", "stats", str(tmp_path / "ds")]) == 0
    table = capsys.readouterr().out
    assert "train    plug_insertion                  4         2       40" in table
    assert "heldout  board_wiping                    1         1       10" in table
