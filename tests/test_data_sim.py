"""The data pipeline on real simulator demonstrations: every task of the sim suite, end to end.

Generates 2 expert episodes per task (32 px cameras, ~10 s in all), writes one dataset, reads it back,
checks paper-sized windows against the raw episodes by hand-computed indices and resumes a loader.
"""

from __future__ import annotations

import mujoco  # noqa: F401  (a hard dependency: a broken install must fail here, not skip)
import numpy as np
import pytest

from openpi_bridge.norm_stats import quantile_normalize
from psr_jax.config import get_config
from psr_jax.data.loader import LoaderConfig, WindowLoader
from psr_jax.data.normalization import TaskNormalizer
from psr_jax.data.rlds import RLDSDataset, write_dataset
from psr_jax.data.windowing import WindowConfig, make_window


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory):
    from psr_eval.sim.generate import expert_episodes
    from psr_eval.sim.tasks import TASK_NAMES

    raw = [ep for task in TASK_NAMES for ep in expert_episodes(task, episodes=2, seed=0, image_size=32)]
    out = tmp_path_factory.mktemp("sim") / "ds"
    write_dataset(out, raw, name="sim_suite", heldout_fraction=0.5)  # per task: the first episode held out
    return RLDSDataset(out), raw, TASK_NAMES


def test_every_task_round_trips(sim_data):
    ds, raw, tasks = sim_data
    assert ds.tasks == tuple(sorted(tasks))
    assert [e["task"] for e in ds.entries("heldout")] == list(tasks) == [e["task"] for e in ds.entries("train")]
    by_key = {(r["episode_metadata"]["task"], r["episode_metadata"]["seed"]): r for r in raw}
    for split in ds.splits:
        for i, entry in enumerate(ds.entries(split)):
            ep, r = ds.episode(split, i), by_key[(entry["task"], entry["seed"])]
            obs = r["steps"]["observation"]
            for key in ("ft", "joint_state", "joint_effort", "base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"):
                got = ep.images[key] if key.endswith("rgb") else getattr(ep, key)
                np.testing.assert_array_equal(got, np.asarray(obs[key]).astype(got.dtype), err_msg=f"{entry['task']} {key}")
            np.testing.assert_array_equal(ep.action, r["steps"]["action"])
            np.testing.assert_array_equal(ep.is_terminal, r["steps"]["is_terminal"])
            assert ep.language_instruction == r["steps"]["language_instruction"] and ep.success == r["episode_metadata"]["success"]


def test_paper_windows_by_hand(sim_data):
    ds, _, tasks = sim_data
    cfg = WindowConfig.from_psr(get_config("paper"), image_size=(48, 48))  # h 12, k = p 30, A 32, effort 20
    norm = TaskNormalizer({t: ds.norm_stats(t) for t in tasks})
    for i, entry in enumerate(ds.entries("train")):
        ep = ds.episode("train", i)
        stats, n = ds.norm_stats(entry["task"]), ep.num_steps
        q = lambda key, x, stats=stats: quantile_normalize(x, stats[key], key=key)  # noqa: E731
        for t in (0, 5, n - 31, n - 30, n - 1):
            w = make_window(ep, t, norm, cfg)
            np.testing.assert_array_equal(w["history_mask"], np.arange(t - 11, t + 1) >= 0)
            np.testing.assert_array_equal(w["action_pad_mask"], np.arange(t, t + 30) <= n - 1)
            np.testing.assert_array_equal(w["future_mask"], np.arange(t + 1, t + 31) <= n - 1)
            np.testing.assert_array_equal(w["joint_mask"], np.arange(32) < 14)
            assert w["displacement_mask"].any() == (t + 30 <= n - 1)
            np.testing.assert_array_equal(w["ft_history"][-1], q("ft", ep.ft[t]))
            np.testing.assert_array_equal(w["joint_state_history"][-1, :14], q("state", ep.joint_state[t]))
            np.testing.assert_array_equal(w["joint_state_history"][:, 14:], 0)
            np.testing.assert_array_equal(w["joint_effort_history"][:, 14:], 0)  # 14 efforts padded to 20
            np.testing.assert_array_equal(w["actions"][0, :14], q("actions", ep.action[t]))
            if t + 30 <= n - 1:
                np.testing.assert_array_equal(w["future_effort"][29, :14], q("joint_effort", ep.joint_effort[t + 30]))
                # The raw displacement with the dataset's own displacement stats for p = 30 (written
                # by write_dataset from the training split).
                want = q("displacement_p30", ep.joint_state[t + 30] - ep.joint_state[t])
                np.testing.assert_allclose(w["displacement"][:14], want, atol=1e-5)
                np.testing.assert_allclose(w["displacement_zero"][:14], q("displacement_p30", np.zeros(14)), atol=1e-6)
            assert w["images"]["base_0_rgb"].shape == (48, 48, 3)


def test_loader_resumes_on_sim_data(sim_data):
    ds, _, _ = sim_data
    cfg = WindowConfig.from_psr(get_config("tiny"), image_size=(32, 32))
    lc = LoaderConfig(batch_size=16, seed=1)
    with WindowLoader(ds, cfg, lc, process_index=0, process_count=1) as run:
        next(run)
        state = run.state()
        ref = [next(run) for _ in range(2)]
    with WindowLoader(ds, cfg, lc, process_index=0, process_count=1) as resumed:
        resumed.restore(state)
        for a in ref:
            b = next(resumed)
            for key in ("ft_history", "actions", "future_effort", "displacement"):
                np.testing.assert_array_equal(a[key], b[key])
            np.testing.assert_array_equal(a["images"]["right_wrist_0_rgb"], b["images"]["right_wrist_0_rgb"])
