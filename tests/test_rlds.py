"""RLDS writer/reader: round trip, per-task split, norm stats of the training split, atomic writes."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from openpi_bridge.norm_stats import load_norm_stats
from psr_jax.data.episode import EpisodeError
from psr_jax.data.rlds import DatasetError, RLDSDataset, heldout_by_fraction, read_dataset, write_dataset
from psr_jax.data.synthetic import synthetic_episode

TASKS = ("plug_insertion", "board_wiping")


def _episodes():
    # 5 episodes per task, lengths 10..14; seeds 0..4 (task a) and 10..14 (task b).
    return [synthetic_episode(task, 10 * ti + i, 10 + i) for ti, task in enumerate(TASKS) for i in range(5)]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = tmp_path_factory.mktemp("rlds") / "ds"
    eps = _episodes()
    write_dataset(out, iter(eps), name="synthetic", heldout_fraction=0.2)
    return out, eps


def test_split_rule_is_per_task_round_half_up():
    assert [i for i in range(30) if heldout_by_fraction(i, 0.1)] == [4, 14, 24]
    assert [i for i in range(5) if heldout_by_fraction(i, 0.2)] == [2]
    assert sum(heldout_by_fraction(i, 0.25) for i in range(50)) == 13  # round(12.5) half up
    assert not any(heldout_by_fraction(i, 0.0) for i in range(10))
    with pytest.raises(ValueError, match=r"heldout_fraction must be in \[0, 1\)"):
        heldout_by_fraction(0, 1.0)


def test_layout_and_manifest(written):
    out, eps = written
    names = sorted(os.listdir(out))
    assert names == ["dataset_info.json", "features.json", "norm_stats", "psr_dataset.json",
                     "steps", "synthetic-heldout.array_record-00000-of-00001", "synthetic-train.array_record-00000-of-00001"]
    assert sorted(os.listdir(out / "norm_stats")) == sorted(TASKS)
    assert sorted(os.listdir(out / "steps")) == ["heldout-images.array_record", "heldout-sensors.array_record",
                                                 "train-images.array_record", "train-sensors.array_record"]
    # No temporary siblings remain.
    assert os.listdir(out.parent) == ["ds"]
    ds = RLDSDataset(out)
    assert ds.splits == ("train", "heldout") and ds.tasks == tuple(sorted(TASKS))
    # Index 2 of each task is held out (fraction 0.2 of 5 episodes).
    held = [(e["task"], e["seed"]) for e in ds.entries("heldout")]
    assert held == [("plug_insertion", 2), ("board_wiping", 12)]
    assert [e["seed"] for e in ds.entries("train")] == [0, 1, 3, 4, 10, 11, 13, 14]
    assert [e["num_steps"] for e in ds.entries("train")] == [10, 11, 13, 14, 10, 11, 13, 14]
    assert ds.manifest["spec"] == {"cameras": ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"], "ft_channels": 12,
                                   "joint_dim": 7, "effort_channels": 7, "action_dim": 7, "image_size": [16, 16]}


def test_read_back_equals_raw(written):
    out, eps = written
    by_seed = {e.seed: e for e in eps}
    back = list(read_dataset(out))
    assert [e.seed for e in back] == [0, 1, 3, 4, 10, 11, 13, 14, 2, 12]
    for ep in back:
        raw = by_seed[ep.seed]
        assert (ep.task, ep.success, ep.language_instruction, ep.num_steps) == (raw.task, raw.success, raw.language_instruction, raw.num_steps)
        for field in ("ft", "joint_state", "joint_effort", "action", "reward", "is_first", "is_last", "is_terminal"):
            np.testing.assert_array_equal(getattr(ep, field), getattr(raw, field), err_msg=field)
        for cam, img in raw.images.items():
            np.testing.assert_array_equal(ep.images[cam], img, err_msg=cam)
    # The raw record keeps the RLDS nesting, steps indexed one by one.
    ds = RLDSDataset(out)
    step = ds.record("train", 2)["steps"][5]
    assert step["observation"]["ft"][0] == np.float32(3 + 0.01 * 5) and step["language_instruction"] == b"do the plug insertion"


def test_norm_stats_training_split_only(written):
    out, eps = written
    for task in TASKS:
        stats = load_norm_stats(out / "norm_stats" / task)  # openpi's layout: <dir>/norm_stats.json
        # openpi's keys, plus the delta-action stats for the stored horizons (the episodes are too short for
        # the default displacement horizon p = 30)
        assert sorted(stats) == ["actions", "actions_delta_k10", "actions_delta_k30", "ft", "joint_effort", "state"]
        train = [e for e in eps if e.task == task and e.seed % 10 != 2]
        ft = np.concatenate([e.ft for e in train]).astype(np.float64)
        np.testing.assert_allclose(stats["ft"].q01, np.quantile(ft, 0.01, axis=0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(stats["ft"].q99, np.quantile(ft, 0.99, axis=0), rtol=0, atol=1e-12)
        state = np.concatenate([e.joint_state for e in train]).astype(np.float64)
        np.testing.assert_allclose(stats["state"].mean, state.mean(0), atol=1e-12)
        assert stats["actions"].num_channels == 7 and stats["joint_effort"].num_channels == 7
    body = json.loads((out / "norm_stats" / "plug_insertion" / "norm_stats.json").read_text())
    assert sorted(body["norm_stats"]["ft"]) == ["mean", "q01", "q99", "std"]


def test_displacement_stats_per_horizon_from_the_training_split(tmp_path):
    """Paper: q01/q99 of s_{t+p} - s_t over the task's training windows, under the extra key
    `displacement_p{p}`; horizons whose windows the episodes are too short for are not written."""
    eps = _episodes()
    out = write_dataset(tmp_path / "ds", iter(eps), name="synthetic", heldout_fraction=0.2, displacement_horizons=(3, 40),
                        delta_action_horizons=())
    for task in TASKS:
        stats = load_norm_stats(out / "norm_stats" / task)
        assert sorted(stats) == ["actions", "displacement_p3", "ft", "joint_effort", "state"]
        train = [e for e in eps if e.task == task and e.seed % 10 != 2]
        d = np.concatenate([e.joint_state[3:].astype(np.float64) - e.joint_state[:-3] for e in train])
        np.testing.assert_allclose(stats["displacement_p3"].q01, np.quantile(d, 0.01, axis=0), atol=1e-12)
        np.testing.assert_allclose(stats["displacement_p3"].q99, np.quantile(d, 0.99, axis=0), atol=1e-12)
    body = json.loads((out / "norm_stats" / "plug_insertion" / "norm_stats.json").read_text())
    assert sorted(body["norm_stats"]["displacement_p3"]) == ["mean", "q01", "q99", "std"]  # openpi's layout


def test_heldout_seeds_override_and_no_heldout(tmp_path):
    eps = _episodes()
    write_dataset(tmp_path / "a", eps, name="x", heldout_seeds=[0, 13])
    ds = RLDSDataset(tmp_path / "a")
    assert [(e["task"], e["seed"]) for e in ds.entries("heldout")] == [("plug_insertion", 0), ("board_wiping", 13)]
    write_dataset(tmp_path / "b", eps, name="x", heldout_fraction=0.0)
    ds = RLDSDataset(tmp_path / "b")
    assert ds.splits == ("train",) and len(ds.source("heldout")) == 0 and len(ds.entries("train")) == 10


class _Boom(RuntimeError):
    pass


def test_interrupted_generation_leaves_nothing(tmp_path):
    eps = _episodes()

    def stream():
        yield from eps[:3]
        raise _Boom("simulator crashed")

    with pytest.raises(_Boom):
        write_dataset(tmp_path / "ds", stream(), name="x")
    assert os.listdir(tmp_path) == []

    def interrupted():
        yield eps[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_dataset(tmp_path / "ds", interrupted(), name="x")
    assert os.listdir(tmp_path) == []


def test_existing_dataset_kept_unless_overwrite(tmp_path):
    eps = _episodes()
    write_dataset(tmp_path / "ds", eps[:5], name="x", heldout_fraction=0.0)
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_dataset(tmp_path / "ds", eps, name="x")

    def failing():
        yield eps[5]
        raise _Boom

    with pytest.raises(_Boom):
        write_dataset(tmp_path / "ds", failing(), name="x", overwrite=True)
    assert len(RLDSDataset(tmp_path / "ds").entries("train")) == 5  # the old dataset is untouched
    write_dataset(tmp_path / "ds", eps, name="x", heldout_fraction=0.0, overwrite=True)
    assert len(RLDSDataset(tmp_path / "ds").entries("train")) == 10
    assert os.listdir(tmp_path) == ["ds"]


def test_bad_episode_mid_stream_names_it_and_writes_nothing(tmp_path):
    eps = [e.to_dict() for e in _episodes()]
    eps[6]["steps"]["observation"]["ft"][4, 11] = np.nan
    with pytest.raises(EpisodeError, match=r"episode '#6 \(board_wiping, seed 11\)', step 4, key 'steps/observation/ft': non-finite value nan in channel 11"):
        write_dataset(tmp_path / "ds", eps, name="x")
    eps = [e.to_dict() for e in _episodes()]
    eps[3]["steps"]["observation"]["joint_state"] = np.zeros((13, 8), np.float32)  # other episodes have 7 joints
    with pytest.raises(EpisodeError, match=r"episode '#3 \(plug_insertion, seed 3\)', key 'steps/observation/joint_state': expected 7 channels, got 8"):
        write_dataset(tmp_path / "ds", eps, name="x")
    assert os.listdir(tmp_path) == []


def test_every_episode_held_out_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="every one of the 2 episodes is held out"):
        write_dataset(tmp_path / "ds", _episodes()[:2], name="x", heldout_seeds=[0, 1])
    assert os.listdir(tmp_path) == []


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="snake_case"):
        write_dataset(tmp_path / "ds", _episodes(), name="My-Data")
    with pytest.raises(ValueError, match="no episodes"):
        write_dataset(tmp_path / "ds", [], name="x")
    assert os.listdir(tmp_path) == []


def test_foreign_tfrecord_needs_tensorflow(tmp_path):
    pytest.importorskip("tensorflow_datasets")
    try:
        import tensorflow  # noqa: F401

        pytest.skip("tensorflow is installed")
    except ImportError:
        pass
    (tmp_path / "dataset_info.json").write_text(json.dumps({"name": "droid", "fileFormat": "tfrecord"}))
    with pytest.raises(DatasetError, match=r"install the `tf` extra: pip install 'psr-jax\[tf\]'"):
        next(read_dataset(tmp_path))
    with pytest.raises(DatasetError, match="not a dataset directory"):
        RLDSDataset(tmp_path / "nowhere")


def test_tfrecord_round_trip_with_tensorflow(tmp_path):
    # Runs only where the optional `tf` extra is installed (pip install 'psr-jax[tf]').
    pytest.importorskip("tensorflow")
    eps = _episodes()[:4]
    write_dataset(tmp_path / "ds", eps, name="x", heldout_fraction=0.25, file_format="tfrecord")
    assert any(".tfrecord" in n for n in os.listdir(tmp_path / "ds"))
    with pytest.raises(DatasetError, match="no random access"):
        RLDSDataset(tmp_path / "ds")
    back = list(read_dataset(tmp_path / "ds"))
    assert [e.seed for e in back] == [0, 2, 3, 1]  # episode 1 of 4 held out (round(2 x 0.25) = 1)
    for ep in back:
        raw = eps[ep.seed]
        np.testing.assert_array_equal(ep.ft, raw.ft)
        np.testing.assert_array_equal(ep.images["base_0_rgb"], raw.images["base_0_rgb"])
        assert ep.language_instruction == raw.language_instruction and ep.success == raw.success
    renamed = list(read_dataset(tmp_path / "ds", "heldout", rename={"joint_effort": "joint_state", "joint_state": "joint_effort"}))
    np.testing.assert_array_equal(renamed[0].joint_effort, eps[1].joint_state)


def test_splits_over_tfds_memory_buffer_write_without_tensorflow(tmp_path, monkeypatch):
    """tfds spills a split past its in-memory buffer (1 GB) to bucket files, through tf.io.gfile: without
    TensorFlow, write_dataset gives it local files (here the buffer is cut to 1 kB to force the spill)."""
    from tensorflow_datasets.core import shuffle

    monkeypatch.setattr(shuffle, "MAX_MEM_BUFFER_SIZE", 1000)
    eps = [synthetic_episode("plug_insertion", s, 10 + s) for s in range(6)]
    ds = RLDSDataset(write_dataset(tmp_path / "ds", eps, name="synthetic", heldout_fraction=0.2))
    assert [ds.episode("train", i).seed for i in range(5)] == [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(ds.episode("train", 2).images["base_0_rgb"], eps[3].images["base_0_rgb"])
    assert shuffle._Bucket.__name__ == "_Bucket"  # restored
