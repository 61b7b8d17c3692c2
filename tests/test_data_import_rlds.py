"""`psr data import --format rlds`: an Open-X-style tfrecord RLDS dataset (written here through tfds and
re-framed as tfrecord shards, no TensorFlow) with forces [T, 50, 6] at 20 Hz, one PNG camera (and an unmapped
depth camera), no efforts and a 4-dim action imports through a mapping file: forces reduced (mean over the 50 sub-samples), resampled to 30 Hz, efforts masked; its
windows load through `WindowLoader` and run through PSR-VLA's Stage-1 loss (Eq. (1)), which ignores the
masked channels bit for bit.

Source values (episode e, step k at 20 Hz, sub-sample s, channel c), chosen linear in k so that linear
interpolation is exact and the expected values are computed here by hand:

    force[k, s, c] = e + k + 0.01 s + c  -> mean over s: e + k + 0.245 + c
    state[k, c]    = 0.1 k + c + e       action[k] = (k, -k, 2k, e)       image[k] = flat gray 5 k
"""

from __future__ import annotations

import io
import json
import pathlib
import struct

import numpy as np
import pytest
import tensorflow_datasets as tfds
from psr_eval.programs.cli import main

from psr_jax.data.importer import import_dataset
from psr_jax.data.mapping import ImportMapping
from psr_jax.data.rlds import RLDSDataset

STEPS, EPISODES, HZ = 30, 4, 20
MAPPING = {
    "task": "openx_insert",
    "fps": HZ,
    "language": {"key": "language_instruction"},
    "cameras": {"base_0_rgb": "observation/image"},
    "ft": [{"key": "observation/force", "reduce": "mean", "axis": 0}],
    "joint_state": ["observation/state"],
    "action": ["action"],
}


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, "PNG")
    return buf.getvalue()


def openx_dataset(root, episodes=EPISODES, steps_per_episode=STEPS, image=16, shards=2):
    """Writes the Open-X-like tfrecord dataset (the module docstring's values); returns its directory.

    No TensorFlow: tfds writes it as array_record (images given as PNG bytes, as Open-X stores them),
    then every record is re-framed into `shards` tfrecord shards (uint64 length, masked CRC32C, bytes,
    masked CRC32C) and dataset_info.json is switched to tfrecord with those shard lengths (`shards=0`:
    kept as array_record).
    """

    class OpenXLike(tfds.core.GeneratorBasedBuilder, skip_registration=True):
        VERSION = tfds.core.Version("1.0.0")
        code_path = None

        def _info(self):
            return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({
                "steps": tfds.features.Dataset({
                    "observation": {
                        "image": tfds.features.Image(shape=(image, image, 3)),
                        "depth": tfds.features.Image(shape=(image, image, 1)),  # never mapped: never decoded
                        "force": tfds.features.Tensor(shape=(50, 6), dtype=np.float32),
                        "state": tfds.features.Tensor(shape=(7,), dtype=np.float32),
                    },
                    "action": tfds.features.Tensor(shape=(4,), dtype=np.float32),
                    "language_instruction": tfds.features.Text(),
                    "is_first": np.bool_, "is_last": np.bool_, "is_terminal": np.bool_,
                    "reward": np.float32,
                }),
                "episode_metadata": {"file_path": tfds.features.Text()},
            }), disable_shuffling=True)

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            depth = _png(np.zeros((image, image, 1), np.uint8)[..., 0])
            for e in range(episodes):
                k = np.arange(steps_per_episode)
                force = (e + k[:, None, None] + 0.01 * np.arange(50)[None, :, None] + np.arange(6)).astype(np.float32)
                state = (0.1 * k[:, None] + np.arange(7) + e).astype(np.float32)
                action = np.stack([k, -k, 2 * k, np.full(steps_per_episode, e)], 1).astype(np.float32)
                steps = [{"observation": {"image": _png(np.full((image, image, 3), 5 * i % 256, np.uint8)), "depth": depth,
                                          "force": force[i], "state": state[i]},
                          "action": action[i], "language_instruction": "insert the plug",
                          "is_first": i == 0, "is_last": i == steps_per_episode - 1,
                          "is_terminal": i == steps_per_episode - 1, "reward": 0.0}
                         for i in range(steps_per_episode)]
                yield e, {"steps": steps, "episode_metadata": {"file_path": f"ep{e}"}}

    OpenXLike.name = "openx_like"
    builder = OpenXLike(data_dir=str(root), file_format="array_record")
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(try_download_gcs=False))
    return to_tfrecord(pathlib.Path(builder.data_dir), shards) if shards else builder.data_dir


def to_tfrecord(path: pathlib.Path, shards: int) -> str:
    """Rewrites an array_record tfds directory's train split as `shards` tfrecord shards (see above)."""
    import google_crc32c
    from array_record.python.array_record_module import ArrayRecordReader

    def masked(data: bytes) -> bytes:
        crc = google_crc32c.value(data)
        return struct.pack("<I", (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF)

    records = []
    for f in sorted(path.glob("*-train.array_record-*")):
        reader = ArrayRecordReader(str(f))
        records += reader.read_all()
        reader.close()
        f.unlink()
    bounds = np.linspace(0, len(records), shards + 1).round().astype(int)
    for s in range(shards):
        with (path / f"openx_like-train.tfrecord-{s:05d}-of-{shards:05d}").open("wb") as out:
            for rec in records[bounds[s]:bounds[s + 1]]:
                length = struct.pack("<Q", len(rec))
                out.write(length + masked(length) + rec + masked(rec))
    info = json.loads((path / "dataset_info.json").read_text())
    info["fileFormat"] = "tfrecord"
    (split,) = info["splits"]
    split["shardLengths"] = [str(int(b - a)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    (path / "dataset_info.json").write_text(json.dumps(info))
    return str(path)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    root = tmp_path_factory.mktemp("openx")
    src = openx_dataset(root / "tfds")
    out = root / "imported"
    report = import_dataset(src, out, fmt="rlds", mapping=ImportMapping.from_dict(MAPPING), heldout_fraction=0.25)
    return src, out, report


def test_forces_reduced_resampled_to_30hz_efforts_absent(imported):
    _, out, report = imported
    n = int(np.floor((STEPS - 1) / HZ * 30 + 1e-6)) + 1  # 44 frames at 30 Hz from 30 steps at 20 Hz
    assert (report.episodes_written, report.frames, report.source_fps) == (EPISODES, EPISODES * n, HZ)
    ds = RLDSDataset(out)
    assert (ds.spec.ft_channels, ds.spec.effort_channels, ds.spec.action_dim, ds.spec.cameras) == (6, 0, 4, ("base_0_rgb",))
    for split, i in (("train", 0), ("train", 2), ("heldout", 0)):
        ep = ds.episode(split, i)
        e = ep.seed
        pos = np.arange(n) * HZ / 30  # source position of each 30 Hz frame
        prev = np.floor(pos + 1e-6).astype(int)
        np.testing.assert_allclose(ep.ft, e + pos[:, None] + 0.245 + np.arange(6), rtol=1e-5)
        np.testing.assert_allclose(ep.joint_state, 0.1 * pos[:, None] + np.arange(7) + e, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(ep.action, np.stack([prev, -prev, 2 * prev, np.full(n, e)], 1))
        np.testing.assert_array_equal(ep.images["base_0_rgb"][:, 0, 0, 0], 5 * prev)
        assert ep.joint_effort.shape == (n, 0) and ep.language_instruction == "insert the plug"


def test_cli_reports_speed_and_bad_mapping_is_one_line(imported, tmp_path, capsys):
    src, _, _ = imported
    m = tmp_path / "map.json"
    m.write_text(json.dumps(MAPPING))
    assert main(["data", "import", "--format", "rlds", "--map", str(m), src, str(tmp_path / "out")]) == 0
    line = capsys.readouterr().out
    assert f"imported {EPISODES} of {EPISODES} episodes" in line and "source frames/s" in line
    m.write_text(json.dumps({**MAPPING, "ft": [{"key": "observation/force"}]}))  # [50, 6] per step, no reduction
    assert main(["data", "import", "--format", "rlds", "--map", str(m), src, str(tmp_path / "out2")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("psr data import: episode 'train[0]', key 'observation/force': shape does not fit the mapping")
    assert "needs a 'reduce'" in err and not (tmp_path / "out2").exists()
    m.write_text(json.dumps({k: v for k, v in MAPPING.items() if k != "fps"}))
    assert main(["data", "import", "--format", "rlds", "--map", str(m), src, str(tmp_path / "out3")]) == 2
    assert "need \"fps\" in the mapping file" in capsys.readouterr().err


@pytest.fixture(scope="module")
def small_vla():
    from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig
    from psr_jax.psr_vla import PSRVLA, tiny_config_for

    pi05 = Pi05Config(
        paligemma=GemmaConfig(width=32, depth=6, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8),
        action_expert=GemmaConfig(width=16, depth=6, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=8),
        siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=(14, 14)),
        action_dim=16, action_horizon=4, max_token_len=48, vocab_size=512, dtype="float32", image_resolution=(28, 28),
    )
    base = tiny_config_for(pi05)
    return PSRVLA(base.replace(psr=base.psr.replace(history=3)), remat=False)  # C_ft 12, C_eff 20 (the paper's)


@pytest.fixture(scope="module")
def training_inputs(imported, small_vla, tmp_path_factory):
    """The imported dataset, the model's window config and a tokenizer trained on its prompts."""
    from psr_train import prompts

    from openpi_bridge.tokenizer import PaligemmaTokenizer
    from psr_jax.data.loader import LoaderConfig, WindowLoader
    from psr_jax.data.windowing import WindowConfig

    ds = RLDSDataset(imported[1])
    window_config = WindowConfig.from_psr(small_vla.config.psr, image_size=(28, 28))
    with WindowLoader(ds, window_config, LoaderConfig(batch_size=4, shuffle=False, prefetch=0)) as loader:
        sentences = prompts.prompt_sentences(ds.episodes("train"), loader.normalizer)
    tokenizer = PaligemmaTokenizer(prompts.train_tokenizer(sentences, tmp_path_factory.mktemp("tok") / "spm", 512), max_len=48)
    return ds, window_config, tokenizer


def test_windows_load_and_run_through_the_stage1_loss_with_masked_channels(training_inputs, small_vla, random_params):
    import jax
    from psr_train.step import make_loss_fns

    from psr_jax.data.loader import LoaderConfig, WindowLoader

    ds, window_config, tokenizer = training_inputs
    model = small_vla
    assert (window_config.ft_dim, window_config.effort_dim) == (12, 20)
    with WindowLoader(ds, window_config, LoaderConfig(batch_size=4, seed=1), tokenizer=tokenizer.tokenize) as loader:
        batch = next(iter(loader))
    np.testing.assert_array_equal(batch["ft_mask"], np.broadcast_to(np.arange(12) < 6, (4, 12)))
    np.testing.assert_array_equal(batch["effort_mask"], np.zeros((4, 20), bool))  # no efforts
    assert batch["image_masks"]["base_0_rgb"].all() and not batch["image_masks"]["left_wrist_0_rgb"].any()

    params = random_params(model.abstract_params(), 0)  # the masks must hold for any parameters (no init to compile)
    stage1 = jax.jit(make_loss_fns(model)["stage1"])
    loss, metrics = stage1(params, jax.random.key(1, impl="rbg"), batch)
    assert np.isfinite(float(loss)) and float(metrics["mse/ft"]) > 0
    assert float(metrics["mse/effort"]) == 0.0  # every effort channel masked: no valid element (the Eq. (1) term is 0)
    garbage = dict(batch)
    for key, index in (("ft_history", (..., slice(6, None))), ("future_ft", (..., slice(6, None))),
                       ("joint_effort_history", ...), ("future_effort", ...)):
        x = np.array(batch[key])
        x[index] = 1e3 * np.random.default_rng(0).normal(size=x[index].shape)
        garbage[key] = x
    loss2, metrics2 = stage1(params, jax.random.key(1, impl="rbg"), garbage)
    assert float(loss2) == float(loss)
    assert all(np.array_equal(np.asarray(metrics2[k]), np.asarray(metrics[k])) for k in metrics)


@pytest.mark.slow
def test_psr_train_stage1_sim_tiny_runs_on_the_imported_dataset(imported, tmp_path):
    """`psr train stage1 --preset sim_tiny` on the import (6 F/T channels of 12, no efforts, one camera of
    three, a 4-dim action): a few steps, finite losses, the effort term masked out entirely."""
    import json

    run = tmp_path / "run"
    assert main(["train", "stage1", "--preset", "sim_tiny", "--data", str(imported[1]), "--out", str(run),
                 "--steps", "4", "--eval-every", "0", "--save-every", "0"]) == 0
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert len(losses) == 4 and all(np.isfinite(losses))
    assert all(r["mse/effort"] == 0.0 for r in rows if "mse/effort" in r)


def test_only_the_mapped_features_are_decoded(imported):
    from psr_jax.data.importer import convert_episode
    from psr_jax.data.rlds_source import RLDSSource

    reader = RLDSSource(imported[0])
    mapping = ImportMapping.from_dict(MAPPING)
    for src in reader.episodes():
        convert_episode(src, mapping, source_fps=HZ)
    # The unmapped depth camera and the RLDS flags / reward / metadata are parsed but never decoded.
    assert reader.decoded == {"observation/image", "observation/force", "observation/state", "action", "language_instruction"}


def _truncated_copy(src, tmp_path, cut=100):
    import shutil

    bad = tmp_path / "bad_src"
    shutil.copytree(src, bad)
    shard = bad / "openx_like-train.tfrecord-00000-of-00002"  # episodes 0 and 1
    data = shard.read_bytes()
    if cut:
        shard.write_bytes(data[:-cut])  # episode 1's record loses its last bytes
    return bad, shard


def test_truncated_tfrecord_shard_is_one_line_or_skipped_with_its_episodes(imported, tmp_path, capsys):
    bad, shard = _truncated_copy(imported[0], tmp_path)
    m = tmp_path / "map.json"
    m.write_text(json.dumps(MAPPING))
    out = tmp_path / "out"
    assert main(["data", "import", "--format", "rlds", "--map", str(m), str(bad), str(out)]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("psr data import:")]  # the rest: the progress bar
    assert len(lines) == 1 and lines[0].startswith(f"psr data import: {shard}: truncated tfrecord shard: record 1 has ")
    assert "Traceback" not in err and not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad_src", "map.json"]
    assert main(["data", "import", "--format", "rlds", "--map", str(m), str(bad), str(out), "--skip-bad-episodes",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (report["episodes_read"], report["episodes_written"], report["num_skipped"]) == (4, 3, 1)
    assert report["skipped"][0]["episode"] == "train[1]" and str(shard) in report["skipped"][0]["error"]
    assert sorted(e["seed"] for e in RLDSDataset(out).manifest["episodes"]) == [0, 2, 3]  # every readable one


def test_corrupt_record_fails_its_crc_and_missing_shard_is_named(imported, tmp_path):
    from psr_jax.data.source import SourceFileError

    bad, shard = _truncated_copy(imported[0], tmp_path, cut=0)
    original = shard.read_bytes()
    data = bytearray(original)
    data[len(data) // 4] ^= 0xFF  # a flipped byte inside episode 0's record
    shard.write_bytes(bytes(data))
    mapping = ImportMapping.from_dict(MAPPING)
    with pytest.raises(SourceFileError, match=r"corrupt tfrecord shard: record 0's data fails its CRC"):
        import_dataset(bad, tmp_path / "out", fmt="rlds", mapping=mapping)
    # Skipping: the bad shard's two episodes are skipped, the other shard's two imported.
    report = import_dataset(bad, tmp_path / "out", fmt="rlds", mapping=mapping, skip_bad_episodes=True, heldout_fraction=0.0)
    assert (report.episodes_written, [s["episode"] for s in report.skipped]) == (2, ["train[0]", "train[1]"])
    shard.write_bytes(original)
    other = bad / "openx_like-train.tfrecord-00001-of-00002"
    other.unlink()
    with pytest.raises(SourceFileError, match=f"{other}: shard file missing"):
        import_dataset(bad, tmp_path / "out2", fmt="rlds", mapping=mapping, skip_bad_episodes=False)


@pytest.mark.slow
def test_openx_with_a_truncated_shard_imports_trains_and_logs_strict_json(imported, tmp_path, capsys):
    """The issue's end-to-end check: an Open-X-style dataset (F/T as 50 sub-samples per step, no efforts) with a
    truncated shard imports with --skip-bad-episodes (3 of 4 episodes, one held out by the small-import rule),
    `psr train stage1` runs 3 steps with finite losses and a held-out evaluation, and every metrics.jsonl line
    is strict JSON (the masked effort stream: null, count 0)."""
    bad, _ = _truncated_copy(imported[0], tmp_path)
    m = tmp_path / "map.json"
    m.write_text(json.dumps(MAPPING))
    data = tmp_path / "data"
    assert main(["data", "import", "--format", "rlds", "--map", str(m), str(bad), str(data), "--skip-bad-episodes"]) == 0
    text = capsys.readouterr().out
    assert "imported 3 of 4 episodes (1 skipped)" in text and "held out: train[" in text
    run = tmp_path / "run"
    assert main(["train", "stage1", "--preset", "sim_tiny", "--data", str(data), "--out", str(run),
                 "--steps", "3", "--eval-every", "3", "--save-every", "0"]) == 0

    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")

    rows = [json.loads(line, parse_constant=refuse) for line in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert len(losses) == 3 and all(np.isfinite(losses))
    evals = [r for r in rows if "eval/effort/count" in r]
    assert evals and all(r["eval/effort/count"] == 0 and r["eval/effort/mse"] is None and r["eval/effort/ratio"] is None
                         for r in evals)
    assert all(r["eval/ft/count"] > 0 and np.isfinite(r["eval/ft/mse"]) for r in evals)
