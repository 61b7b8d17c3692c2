"""The per-step store: a window reads its own step's frames and no other image; start-up reads none;
older datasets read as before (with a warning) and `psr data migrate` adds the store."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest

from psr_jax.data.loader import LoaderConfig, WindowLoader
from psr_jax.data.rlds import MANIFEST, RLDSDataset, write_dataset
from psr_jax.data.step_store import decode_frames, encode_frames
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import get_window_config

CFG = get_window_config("tiny")  # h = 3, k = 4, p = 4, 24 px
EPS = [synthetic_episode("plug_insertion", s, 8 + s) for s in range(5)]  # 16 px images


@pytest.fixture(scope="module")
def path(tmp_path_factory):
    out = tmp_path_factory.mktemp("store") / "ds"
    write_dataset(out, EPS, name="synthetic", heldout_fraction=0.2)  # episode 2 held out
    return out


def _no_whole_records(monkeypatch):
    def refuse(self, split, index):
        raise AssertionError(f"read the whole record {split}[{index}] (every image of the episode)")

    monkeypatch.setattr(RLDSDataset, "record", refuse)


def test_frames_round_trip_both_encodings():
    # Rows that go down as well as up: the Up filter's differences wrap mod 256.
    frames = [(np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3) * (77 + i))[::-1].copy() for i in range(3)]
    for enc in ("up-zlib", "raw"):
        out = decode_frames(encode_frames(frames, enc), ("a", "b", "c"), (2, 3), enc)
        for f, cam in zip(frames, "abc", strict=True):
            np.testing.assert_array_equal(out[cam], f)


def test_window_reads_only_its_own_steps_frames(path, monkeypatch):
    _no_whole_records(monkeypatch)
    ds = RLDSDataset(path)
    ds.step_store.image_reads = []
    loader = WindowLoader(ds, CFG, LoaderConfig(batch_size=4, prefetch=0, num_workers=1), process_index=0, process_count=1)
    try:
        assert ds.step_store.image_reads == []  # start-up (index, norm stats, streams) reads no image
        train = [EPS[i] for i in (0, 1, 3, 4)]
        for row in (0, 9, 20, len(loader.index) - 1):
            e, t = (int(v) for v in loader.index[row])
            ds.step_store.image_reads.clear()
            win = loader.window(row)
            assert ds.step_store.image_reads == [("train", e, t)]
            # The frame is the synthetic pattern of that step: (t + 40 i + x + y) mod 256, resized 16 -> 24 px.
            want = loader.window_config
            from psr_jax.data.windowing import image_window

            expect = image_window({c: train[e].images[c][t] for c in want.cameras}, want)
            for cam in want.cameras:
                np.testing.assert_array_equal(win["images"][cam], expect["images"][cam])
        ds.step_store.image_reads.clear()
        batch = loader.build_batch(0, 1)
        rows = loader.batch_indices(0, 1)
        assert sorted(ds.step_store.image_reads) == sorted(("train", int(e), int(t)) for e, t in loader.index[rows])
        assert batch["images"]["base_0_rgb"].shape == (4, 24, 24, 3)
    finally:
        loader.close()
    # The held-out split has its own store records.
    np.testing.assert_array_equal(ds.frames("heldout", 0, 5)["left_wrist_0_rgb"], EPS[2].images["left_wrist_0_rgb"][5])
    ep = ds.sensor_episode("heldout", 0)
    assert ep.images == {} and ep.seed == 2 and ep.language_instruction == EPS[2].language_instruction
    np.testing.assert_array_equal(ep.joint_effort, EPS[2].joint_effort)


def test_old_dataset_warns_reads_as_before_and_migrates(path, tmp_path, monkeypatch):
    from psr_eval.programs.cli import main

    old = tmp_path / "old"
    shutil.copytree(path, old)
    shutil.rmtree(old / "steps")
    manifest = json.loads((old / MANIFEST).read_text())
    del manifest["step_store"]
    (old / MANIFEST).write_text(json.dumps(manifest))
    with pytest.warns(UserWarning, match="psr data migrate"):
        ds = RLDSDataset(old)
    cfg = LoaderConfig(batch_size=4, prefetch=0, num_workers=1, shuffle=False)
    with WindowLoader(ds, CFG, cfg, process_index=0, process_count=1) as loader:
        before = loader.build_batch(0, 2)
    assert main(["data", "migrate", str(old)]) == 0
    assert json.loads((old / MANIFEST).read_text())["step_store"]["splits"]["train"] == {
        "images": "steps/train-images.array_record", "sensors": "steps/train-sensors.array_record",
        "episodes": 4, "steps": 8 + 9 + 11 + 12}
    _no_whole_records(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = RLDSDataset(old)
    with WindowLoader(ds, CFG, cfg, process_index=0, process_count=1) as loader:
        after = loader.build_batch(0, 2)
    for cam in CFG.cameras:
        np.testing.assert_array_equal(after["images"][cam], before["images"][cam])
    np.testing.assert_array_equal(after["ft_history"], before["ft_history"])
