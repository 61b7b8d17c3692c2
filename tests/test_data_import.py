"""`psr data import --format lerobot`: the fixture written by the real `lerobot` library (tests/fixtures/
lerobot/README.md) imports, resampled from 15 to 30 fps, and its episodes and windows match the source
frames by index; errors name the episode, step and key; --skip-bad-episodes counts; nothing is left at OUT.

The expected values are recomputed here from the closed-form formulas the fixture was written with
(make_fixture.py), not read from the fixture.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest
from psr_eval.programs.cli import main

from openpi_bridge.norm_stats import compute_norm_stats, quantile_normalize
from psr_jax.data.episode import EpisodeError
from psr_jax.data.importer import import_dataset
from psr_jax.data.lerobot import LeRobotDataset
from psr_jax.data.loader import LoaderConfig, WindowLoader
from psr_jax.data.mapping import ImportMapping, MappingError, load_mapping
from psr_jax.data.rlds import RLDSDataset
from psr_jax.data.windowing import WindowConfig

FIXTURES = pathlib.Path(__file__).parent / "fixtures" / "lerobot"
LAYOUTS = [d.name for d in sorted(FIXTURES.iterdir()) if (d / "meta" / "info.json").is_file()]
LENGTHS = (20, 24, 28)  # source frames at 15 fps
TASKS = ("insert the peg", "insert the peg", "wipe the board")
MAP = FIXTURES / "map.json"


def wrench(e, i):
    return 10 * np.cos(0.3 * np.asarray(i, np.float64)[..., None] + np.arange(6)) + e


def state(e, i):
    return np.sin(0.2 * np.asarray(i, np.float64)[..., None] + 0.5 * np.arange(7) + e)


def action(e, i):
    return 0.1 * np.asarray(i, np.float64)[..., None] + np.arange(7) + 10 * e


def expected(e):
    """Episode e at 30 fps: frame j is at j/30 s = source frame j/2 (15 fps)."""
    n = 2 * (LENGTHS[e] - 1) + 1
    j = np.arange(n)
    prev = j // 2
    odd = (j % 2 == 1)[:, None]
    nxt = np.minimum(prev + 1, LENGTHS[e] - 1)
    lin = lambda f: np.where(odd, (f(e, prev) + f(e, nxt)) / 2, f(e, prev))  # noqa: E731  midpoint of neighbours
    return {"n": n, "ft": lin(wrench), "joint_state": lin(state), "action": action(e, prev),
            "top": 10 + 7 * prev, "wrist": 250 - 7 * prev}


@pytest.fixture(scope="module", params=LAYOUTS)
def imported(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"imp_{request.param}") / "ds"
    report = import_dataset(FIXTURES / request.param, out, fmt="lerobot", mapping=load_mapping(MAP),
                            heldout_fraction=0.0, min_steps=31)
    return request.param, out, report


def test_fixture_was_written_by_lerobot_in_both_layouts():
    assert "v2.1" in LAYOUTS, LAYOUTS
    for layout in LAYOUTS:
        ds = LeRobotDataset(FIXTURES / layout)
        assert ds.version == layout and ds.fps == 15 and len(ds) == 3
        assert ds.video_keys == ["observation.images.top", "observation.images.wrist"]


def test_episodes_match_the_source_frames_after_resampling(imported):
    _, out, report = imported
    assert (report.episodes_written, report.source_frames, report.frames) == (3, sum(LENGTHS), sum(2 * n - 1 for n in LENGTHS))
    ds = RLDSDataset(out)
    assert ds.spec.cameras == ("base_0_rgb", "left_wrist_0_rgb") and ds.spec.ft_channels == 6
    assert ds.spec.effort_channels == 0  # no efforts in the source: the stream is absent
    for i, e in enumerate(range(3)):
        ep = ds.episode("train", i)
        want = expected(e)
        assert ep.num_steps == want["n"] and ep.seed == e and ep.language_instruction == TASKS[e]
        np.testing.assert_allclose(ep.ft, want["ft"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(ep.joint_state, want["joint_state"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ep.action, want["action"], rtol=1e-6, atol=1e-5)
        # flat gray frames survive the AV1 round trip to within a grey level; neighbours differ by 7
        np.testing.assert_allclose(ep.images["base_0_rgb"].mean(axis=(1, 2, 3)), want["top"], atol=1.0)
        np.testing.assert_allclose(ep.images["left_wrist_0_rgb"].mean(axis=(1, 2, 3)), want["wrist"], atol=1.0)
        assert ep.joint_effort.shape == (want["n"], 0)


def test_norm_stats_are_the_exact_quantiles_of_the_real_channels(imported):
    _, out, _ = imported
    ds = RLDSDataset(out)
    stats = ds.norm_stats("lerobot_fixture")
    ft = np.concatenate([expected(e)["ft"] for e in range(3)])
    exact = compute_norm_stats(ft.astype(np.float32))
    assert stats["ft"].num_channels == 6 and stats["joint_effort"].num_channels == 0
    np.testing.assert_allclose(stats["ft"].q01, exact.q01, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stats["ft"].q99, exact.q99, rtol=1e-5, atol=1e-5)
    report = ds.manifest["import"]
    assert report["frames"] == ft.shape[0] and report["frames_per_second"] > 0 and report["num_skipped"] == 0


def test_windows_match_by_index_with_masks(imported):
    _, out, _ = imported
    ds = RLDSDataset(out)
    cfg = WindowConfig(history=3, action_horizon=4, prediction_horizon=4, action_dim=10, effort_dim=5, ft_dim=12,
                       image_size=(16, 16))
    with WindowLoader(ds, cfg, LoaderConfig(batch_size=4, shuffle=False, prefetch=0)) as loader:
        stats = loader.normalizer.task_stats("lerobot_fixture")
        for row in (0, 5, 40, 100):
            e, t = (int(v) for v in loader.index[row])
            w = loader.window(row)
            want = expected(e)
            ft_t = quantile_normalize(want["ft"][t].astype(np.float32), stats["ft"])
            np.testing.assert_allclose(w["ft_history"][-1, :6], ft_t, atol=1e-4)
            np.testing.assert_array_equal(w["ft_history"][:, 6:], 0)
            np.testing.assert_array_equal(w["ft_mask"], np.arange(12) < 6)
            np.testing.assert_array_equal(w["effort_mask"], np.zeros(5, bool))  # no efforts: the whole stream masked
            act = quantile_normalize(want["action"][t].astype(np.float32), stats["actions"])
            np.testing.assert_allclose(w["actions"][0, :7], act, atol=1e-4)
            assert w["image_masks"]["base_0_rgb"] and w["image_masks"]["left_wrist_0_rgb"]
            assert not w["image_masks"]["right_wrist_0_rgb"]  # the source has no right wrist camera
            np.testing.assert_array_equal(w["images"]["right_wrist_0_rgb"], -1.0)
            gray = want["top"][t] / 127.5 - 1.0
            np.testing.assert_allclose(w["images"]["base_0_rgb"][4:12].mean(), gray, atol=0.02)


def _copy(tmp_path, layout="v2.1"):
    dst = tmp_path / "src"
    shutil.copytree(FIXTURES / layout, dst)
    return dst


def _map(tmp_path, **changes):
    d = json.loads(MAP.read_text()) | changes
    p = tmp_path / "map.json"
    p.write_text(json.dumps(d))
    return p


def test_cli_import_report_and_stats_recompute(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["data", "import", "--format", "lerobot", "--map", str(MAP), str(FIXTURES / "v2.1"), str(out),
                 "--heldout-fraction", "0.34", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes_written"] == 3 and report["fps"] == 30 and report["source_fps"] == 15
    ds = RLDSDataset(out)
    assert [e["split"] for e in ds.manifest["episodes"]] == ["train", "heldout", "train"]
    before = json.loads((out / "norm_stats" / "lerobot_fixture" / "norm_stats.json").read_text())
    (out / "norm_stats" / "lerobot_fixture" / "norm_stats.json").unlink()
    assert main(["data", "stats", str(out), "--recompute", "--json"]) == 0
    after = json.loads((out / "norm_stats" / "lerobot_fixture" / "norm_stats.json").read_text())
    for key, v in before["norm_stats"].items():
        np.testing.assert_allclose(after["norm_stats"][key]["q01"], v["q01"], rtol=1e-6)
        np.testing.assert_allclose(after["norm_stats"][key]["mean"], v["mean"], rtol=1e-6)


def test_errors_name_episode_step_and_key_and_leave_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    # a key the source lacks
    m = _map(tmp_path, ft=["observation.force"])
    assert main(["data", "import", "--format", "lerobot", "--map", str(m), str(FIXTURES / "v2.1"), str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "episode 'episode 0', key 'observation.force': missing" in err and "observation.wrench" in err
    assert not out.exists() and not list(tmp_path.glob(".out*"))
    # a shape the mapping does not fit
    m = _map(tmp_path, ft=[{"key": "observation.wrench", "channels": [0, 9]}])
    with pytest.raises(EpisodeError, match=r"key 'observation.wrench': shape does not fit the mapping: channels \[9\]"):
        import_dataset(FIXTURES / "v2.1", out, fmt="lerobot", mapping=load_mapping(m))
    # too short for the windows: with --skip-bad-episodes counted, not fatal
    with pytest.raises(EpisodeError, match=r"episode 'episode 0', key 'steps': 39 frames at 30 fps .* the 50 frames"):
        import_dataset(FIXTURES / "v2.1", out, fmt="lerobot", mapping=load_mapping(MAP), min_steps=50)
    assert not out.exists()
    report = import_dataset(FIXTURES / "v2.1", out, fmt="lerobot", mapping=load_mapping(MAP), min_steps=50,
                            skip_bad_episodes=True, heldout_fraction=0.0)
    assert report.episodes_written == 1 and [s["episode"] for s in report.skipped] == ["episode 0", "episode 1"]
    assert RLDSDataset(out).manifest["import"]["num_skipped"] == 2


def test_non_finite_value_names_its_source_step(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    src = _copy(tmp_path)
    f = src / "data" / "chunk-000" / "episode_000001.parquet"
    t = pq.read_table(f)
    rows = t["observation.wrench"].to_pylist()
    rows[5][2] = float("nan")
    t = t.set_column(t.column_names.index("observation.wrench"), "observation.wrench",
                     pa.array(rows, type=t.schema.field("observation.wrench").type))
    pq.write_table(t, f)
    with pytest.raises(EpisodeError, match=r"episode 'episode 1', step 5, key 'observation.wrench': non-finite value nan in channel 2"):
        import_dataset(src, tmp_path / "out", fmt="lerobot", mapping=load_mapping(MAP))
    report = import_dataset(src, tmp_path / "out", fmt="lerobot", mapping=load_mapping(MAP), skip_bad_episodes=True,
                            heldout_fraction=0.0)
    assert report.episodes_written == 2 and "step 5" in report.skipped[0]["error"]


def test_interrupted_import_leaves_nothing(tmp_path):
    calls = []

    def interrupt(report):
        calls.append(report.episodes_read)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        import_dataset(FIXTURES / "v2.1", tmp_path / "out", fmt="lerobot", mapping=load_mapping(MAP), on_episode=interrupt)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_mapping_file_errors(tmp_path):
    with pytest.raises(MappingError, match="action: required"):
        ImportMapping.from_dict({"task": "t", "cameras": {"base_0_rgb": "x"}, "joint_state": ["s"]})
    with pytest.raises(MappingError, match=r"unknown cameras \['top'\]"):
        ImportMapping.from_dict({"task": "t", "cameras": {"top": "x"}, "joint_state": ["s"], "action": ["a"]})
    with pytest.raises(MappingError, match=r"ft\[0\]: reduce must be one of"):
        ImportMapping.from_dict({"task": "t", "cameras": {"base_0_rgb": "x"}, "joint_state": ["s"], "action": ["a"],
                                 "ft": [{"key": "f", "reduce": "median"}]})
    p = tmp_path / "bad.json"
    p.write_text("{")
    with pytest.raises(MappingError, match="not valid JSON"):
        load_mapping(p)


def test_image_features_stored_in_parquet(tmp_path):
    """LeRobot "image" features (PNG bytes in the parquet rows, as lerobot writes with use_videos=False)."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq
    from PIL import Image

    src = _copy(tmp_path)
    info = json.loads((src / "meta" / "info.json").read_text())
    for key in ("observation.images.top", "observation.images.wrist"):
        info["features"][key]["dtype"] = "image"
        info["features"][key].pop("info", None)
    (src / "meta" / "info.json").write_text(json.dumps(info))
    shutil.rmtree(src / "videos")
    for e, n in enumerate(LENGTHS):
        f = src / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        t = pq.read_table(f)
        for key, gray in (("observation.images.top", 10 + 7 * np.arange(n)), ("observation.images.wrist", 250 - 7 * np.arange(n))):
            pngs = []
            for g in gray:
                buf = io.BytesIO()
                Image.fromarray(np.full((24, 32, 3), g, np.uint8)).save(buf, format="PNG")
                pngs.append({"bytes": buf.getvalue(), "path": None})
            t = t.append_column(key, pa.array(pngs, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
        pq.write_table(t, f)
    report = import_dataset(src, tmp_path / "out", fmt="lerobot", mapping=load_mapping(MAP), heldout_fraction=0.0)
    assert report.episodes_written == 3
    ep = RLDSDataset(tmp_path / "out").episode("train", 2)
    np.testing.assert_array_equal(ep.images["base_0_rgb"][:, 0, 0, 0], expected(2)["top"])
    np.testing.assert_array_equal(ep.images["left_wrist_0_rgb"][:, 0, 0, 0], expected(2)["wrist"])


def test_truncated_parquet_is_one_line_naming_it_or_skipped(tmp_path, capsys):
    src = _copy(tmp_path)
    f = src / "data" / "chunk-000" / "episode_000001.parquet"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])  # a copy cut short: no parquet footer
    out = tmp_path / "out"
    assert main(["data", "import", "--format", "lerobot", "--map", str(MAP), str(src), str(out)]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("psr data import:")]
    assert len(lines) == 1 and lines[0].startswith(f"psr data import: {f}: unreadable parquet file (")
    assert "episode 1" in lines[0] and "Traceback" not in err and not out.exists()
    assert main(["data", "import", "--format", "lerobot", "--map", str(MAP), str(src), str(out), "--skip-bad-episodes",
                 "--heldout-fraction", "0", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (report["episodes_written"], report["num_skipped"]) == (2, 1)
    assert report["skipped"][0]["episode"] == "episode 1" and str(f) in report["skipped"][0]["error"]
    assert [e["seed"] for e in RLDSDataset(out).manifest["episodes"]] == [0, 2]
    # A missing data file: the same, naming it.
    f.unlink()
    with pytest.raises(EpisodeError, match=f"{f}: data file not found"):
        import_dataset(src, tmp_path / "out2", fmt="lerobot", mapping=load_mapping(MAP))


def test_small_import_holds_out_one_episode_and_says_which(tmp_path, capsys):
    from psr_jax.data.importer import heldout_rule

    out = tmp_path / "out"
    # 3 episodes at the default fraction 0.1 would hold out none: one (the middle one) is held out instead.
    assert main(["data", "import", "--format", "lerobot", "--map", str(MAP), str(FIXTURES / "v2.1"), str(out)]) == 0
    text = capsys.readouterr().out
    assert "--heldout-fraction 0.1 of 3 episodes rounds to none; holding out one (fraction 1/3)" in text
    assert "held out: episode 1" in text
    assert [e["split"] for e in RLDSDataset(out).manifest["episodes"]] == ["train", "heldout", "train"]
    assert heldout_rule(20, 0.1) == (0.1, "") and heldout_rule(3, 0.0) == (0.0, "")
    with pytest.raises(ValueError, match="the only episode cannot be both held out and trained on"):
        heldout_rule(1, 0.1)


def test_train_hint_names_the_import_command_for_an_imported_dataset(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["data", "import", "--format", "lerobot", "--map", str(MAP), str(FIXTURES / "v2.1"), str(out),
                 "--heldout-fraction", "0"]) == 0
    capsys.readouterr()
    assert main(["train", "stage1", "--preset", "sim_tiny", "--data", str(out), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "has no 'heldout' episodes" in err and "psr data import --heldout-fraction > 0" in err
    assert "psr sim generate" not in err
