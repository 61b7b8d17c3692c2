"""examples/aloha_sim without gym-aloha: the LeRobot writer's schema equals the public aloha_sim datasets',
its output imports into our dataset at 50 Hz with the example's map.json, the public-schema fixture imports
with map_public.json, and eval.py's client loop drives a served tiny policy through openpi-client.

The example's writer runs here on plain arrays (numpy, pyarrow, PyAV); nothing imports gym-aloha,
dm_control or openpi-client in this interpreter (openpi-client runs in its own virtualenv, as in
tests/test_serve.py). The real simulator is exercised by examples/aloha_sim/bench_env.py in the example's
environment.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from psr_eval.programs.cli import main as psr_main
from psr_eval.tiny_policy import build_tiny_policy
from psr_train.policy import load_policy
from psr_train.serve import ServeStartError, start_server
from psr_train.temporal_ensemble import EnsembleConfig, TemporalEnsembler

from psr_jax.data.rlds import RLDSDataset

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "aloha_sim"
PUBLIC = pathlib.Path(__file__).resolve().parent / "fixtures" / "aloha_sim_public"
sys.path.insert(0, str(EXAMPLE))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import lerobot_writer  # noqa: E402  (the example's writer: numpy, pyarrow, av)
from openpi_client_driver import client_env, ensure_client_venv  # noqa: E402

EXTRAS = {"observation.images.left_wrist", "observation.images.right_wrist", "observation.ft", "observation.effort"}
VIDEO_META = ("info", "video_info")  # per-video encoder facts (codec, pix_fmt): metadata, not the schema


def schema(features: dict) -> dict:
    return {k: {f: v for f, v in feat.items() if f not in VIDEO_META} for k, feat in features.items()}


def episode_arrays(e: int, n: int, size=(24, 32), rng_seed=0) -> dict[str, np.ndarray]:
    """Closed-form frames: sensors a function of (episode, frame); cameras flat grays per frame."""
    i = np.arange(n, dtype=np.float64)[:, None]
    h, w = size
    gray = lambda base: np.broadcast_to((base + 5 * np.arange(n) + 30 * e).astype(np.uint8)[:, None, None, None],  # noqa: E731
                                        (n, h, w, 3)).copy()
    return {"observation.state": np.sin(0.1 * i + np.arange(14) + e).astype(np.float32),
            "action": np.cos(0.1 * i + np.arange(14) - e).astype(np.float32),
            "observation.ft": (20 * np.sin(0.05 * i + np.arange(12)) + e).astype(np.float32),
            "observation.effort": (3 * np.cos(0.07 * i + np.arange(14)) - e).astype(np.float32),
            "observation.images.top": gray(20), "observation.images.left_wrist": gray(60),
            "observation.images.right_wrist": gray(100)}


def write(root: pathlib.Path, lengths, size=(24, 32), extras=True) -> pathlib.Path:
    writer = lerobot_writer.LeRobotWriter(root, "transfer_cube", image_size=size, extras=extras)
    for e, n in enumerate(lengths):
        arrays = episode_arrays(e, n, size)
        writer.add_episode(arrays if extras else {k: v for k, v in arrays.items() if k not in EXTRAS})
    return writer.finalize()


# ------------------------------------------------------------------------------------------ the schema


def test_writer_schema_equals_the_public_aloha_sim_schema(tmp_path):
    import pyarrow.parquet as pq

    public = json.loads((PUBLIC / "meta" / "info.json").read_text())
    h, w = public["features"]["observation.images.top"]["shape"][:2]
    plain = write(tmp_path / "plain", [3, 2], size=(h, w), extras=False)
    ours = json.loads((plain / "meta" / "info.json").read_text())
    assert ours["codebase_version"] == "v2.1" and public["codebase_version"] == "v2.0"  # v2.1 = v2.0 + episodes_stats
    assert schema(ours["features"]) == schema(public["features"])  # names, order, dtypes, shapes
    assert list(ours["features"]) == list(public["features"])
    for key in ("fps", "robot_type", "data_path", "video_path", "chunks_size", "total_tasks"):
        assert ours[key] == public[key], key
    assert (ours["total_episodes"], ours["total_frames"], ours["splits"]) == (2, 5, {"train": "0:2"})
    # parquet columns: the same names and arrow types (lists of float32, int64 indices, float32 timestamps, bool done)
    got = pq.read_schema(plain / "data/chunk-000/episode_000000.parquet")
    want = pq.read_schema(PUBLIC / "data/chunk-000/episode_000000.parquet")
    assert {f.name: str(f.type) for f in got} == {f.name: str(f.type) for f in want}
    assert (PUBLIC / "videos/chunk-000/observation.images.top/episode_000000.mp4").is_file()
    assert (plain / "videos/chunk-000/observation.images.top/episode_000000.mp4").is_file()
    tasks = [json.loads(line) for line in (plain / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert tasks == [{"task_index": 0, "task": "Pick up the cube with the right arm and transfer it to the left arm."}]
    stats = [json.loads(line) for line in (plain / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert [s["episode_index"] for s in stats] == [0, 1]
    np.testing.assert_allclose(stats[1]["stats"]["action"]["max"], episode_arrays(1, 2)["action"].max(0), rtol=1e-6)

    full = json.loads((write(tmp_path / "full", [2], size=(h, w)) / "meta" / "info.json").read_text())
    extra = {k: v for k, v in schema(full["features"]).items() if k in EXTRAS}
    assert {k: v for k, v in schema(full["features"]).items() if k not in EXTRAS} == schema(public["features"])
    assert extra == {"observation.images.left_wrist": schema(public["features"])["observation.images.top"],
                     "observation.images.right_wrist": schema(public["features"])["observation.images.top"],
                     "observation.ft": {"dtype": "float32", "shape": [12], "names": {"axes": list(lerobot_writer.FT_NAMES)}},
                     "observation.effort": {"dtype": "float32", "shape": [14], "names": {"motors": list(lerobot_writer.MOTORS)}}}
    assert full["total_videos"] == 3


def test_writer_refuses_wrong_shapes_and_an_existing_dataset(tmp_path):
    writer = lerobot_writer.LeRobotWriter(tmp_path / "d", "insertion", image_size=(24, 32))
    bad = episode_arrays(0, 2) | {"observation.ft": np.zeros((2, 6), np.float32)}
    with pytest.raises(ValueError, match=r"observation.ft has shape \[2, 6\], expected \[2, 12\]"):
        writer.add_episode(bad)
    write(tmp_path / "e", [2])
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        lerobot_writer.LeRobotWriter(tmp_path / "e", "insertion")


def test_writer_resumes_an_interrupted_dataset(tmp_path):
    import pyarrow.parquet as pq

    write(tmp_path / "r", [3, 2])
    with pytest.raises(ValueError, match="features differ"):
        lerobot_writer.LeRobotWriter(tmp_path / "r", "transfer_cube", image_size=(48, 64), resume=True)
    writer = lerobot_writer.LeRobotWriter(tmp_path / "r", "transfer_cube", image_size=(24, 32), resume=True)
    assert writer.add_episode(episode_arrays(2, 4)) == 2
    writer.finalize()
    info = json.loads((tmp_path / "r" / "meta" / "info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["splits"]) == (3, 9, {"train": "0:3"})
    episodes = [json.loads(x) for x in (tmp_path / "r" / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [(e["episode_index"], e["length"]) for e in episodes] == [(0, 3), (1, 2), (2, 4)]
    stats = (tmp_path / "r" / "meta" / "episodes_stats.jsonl").read_text().splitlines()
    assert [json.loads(x)["episode_index"] for x in stats] == [0, 1, 2]
    index = pq.read_table(tmp_path / "r" / "data/chunk-000/episode_000002.parquet")["index"].to_pylist()
    assert index == [5, 6, 7, 8]  # global frame index continues after the 5 frames already written


# ------------------------------------------------------------------------------------------ import


def test_generated_dataset_imports_at_50_hz_with_its_values(tmp_path, capsys):
    lengths = (40, 36, 33)
    src = write(tmp_path / "lerobot", lengths)
    out = tmp_path / "ours"
    rc = psr_main(["data", "import", "--format", "lerobot", "--map", str(EXAMPLE / "map.json"), "--fps", "50",
                   "--heldout-fraction", "0.34", str(src), str(out)])
    assert rc == 0, capsys.readouterr().err
    ds = RLDSDataset(out)
    manifest = ds.manifest
    assert manifest["import"]["fps"] == 50 and manifest["import"]["source_fps"] == 50
    assert manifest["import"]["frames"] == sum(lengths)  # 50 Hz in, 50 Hz out: no frame added or dropped
    assert ds.spec.cameras == ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
    assert (ds.spec.ft_channels, ds.spec.effort_channels, ds.spec.joint_dim, ds.spec.action_dim) == (12, 14, 14, 14)
    assert manifest["delta_action_mask"] == ([True] * 6 + [False]) * 2
    seen = set()
    for split in ds.splits:
        for j in range(len(ds.entries(split))):
            ep = ds.episode(split, j)
            e = ep.seed
            seen.add(e)
            want = episode_arrays(e, lengths[e])
            assert ep.num_steps == lengths[e]
            assert ep.language_instruction == "Pick up the cube with the right arm and transfer it to the left arm."
            np.testing.assert_array_equal(ep.joint_state, want["observation.state"])  # identity at the source rate
            np.testing.assert_array_equal(ep.action, want["action"])
            np.testing.assert_array_equal(ep.ft, want["observation.ft"])
            np.testing.assert_array_equal(ep.joint_effort, want["observation.effort"])
            for cam, key in (("base_0_rgb", "top"), ("left_wrist_0_rgb", "left_wrist"), ("right_wrist_0_rgb", "right_wrist")):
                got = ep.images[cam].mean(axis=(1, 2, 3))  # h264 keeps flat grays within a level; frames differ by 5
                np.testing.assert_allclose(got, want[f"observation.images.{key}"].mean(axis=(1, 2, 3)), atol=1.0)
    assert seen == {0, 1, 2} and [len(ds.entries(s)) for s in ("train", "heldout")] == [2, 1]


def test_public_map_imports_the_public_schema_fixture(tmp_path, capsys):
    out = tmp_path / "public"
    rc = psr_main(["data", "import", "--format", "lerobot", "--map", str(EXAMPLE / "map_public.json"), "--fps", "50",
                   "--min-steps", "3", str(PUBLIC), str(out)])
    assert rc == 0, capsys.readouterr().err
    ds = RLDSDataset(out)
    assert ds.spec.cameras == ("base_0_rgb",) and (ds.spec.ft_channels, ds.spec.effort_channels) == (0, 0)
    assert ds.manifest["import"]["frames"] == 6
    for split in ds.splits:
        for j in range(len(ds.entries(split))):
            ep = ds.episode(split, j)
            e, i = ep.seed, np.arange(3)
            state = (0.01 * (np.arange(14) + 1) + 0.1 * e + 0.001 * i[:, None]).astype(np.float32)
            np.testing.assert_array_equal(ep.joint_state, state)
            np.testing.assert_array_equal(ep.action, -state)
            assert ep.images["base_0_rgb"].shape == (3, 480, 640, 3)
            np.testing.assert_allclose(ep.images["base_0_rgb"].mean(axis=(1, 2, 3)), 40 + 60 * i + 20 * e, atol=1.0)
            assert ep.language_instruction == "Insert the peg into the socket."


# ------------------------------------------------------------------------------------------ the client loop


@pytest.fixture(scope="module")
def served_tiny(tmp_path_factory):
    root, episode = build_tiny_policy(tmp_path_factory.mktemp("aloha_serve") / "policy", history=4, flow_steps=2)
    try:
        server = start_server(root, ["--max-batch", "1"])
    except ServeStartError as e:
        pytest.fail(str(e))
    yield root, episode, server
    assert server.stop(timeout_s=30) == 0, server.tail()


def standin_frames(episode, n: int) -> dict[str, np.ndarray]:
    """The tiny policy's expert frames in the example's observation keys (what AlohaSim returns)."""
    cams = {"base_0_rgb": "top", "left_wrist_0_rgb": "left_wrist", "right_wrist_0_rgb": "right_wrist"}
    arrays = {"prompt": np.asarray(episode.language_instruction)}
    for t in range(n):
        o = episode.observation_at(t)
        arrays |= {f"t{t}/images/{cams[c]}": o[c] for c in cams if c in o}
        arrays |= {f"t{t}/qpos": o["joint_state"], f"t{t}/effort": o["joint_effort"], f"t{t}/ft": o["ft"]}
    return arrays


def expected_actions(own, episode, *, replan, decay, steps, success_step):
    """What the loop must execute: the policy's own chunks on the same frames (`own`: a fork of the saved
    policy, reset: one connection's history and noise counter), queried every `replan` steps (the other
    frames observed), first rows executed, ensembled with the project's TemporalEnsembler."""
    own.reset()
    ens = TemporalEnsembler(EnsembleConfig(decay)) if decay is not None else None
    out, queue, t = [], [], 0
    while t < steps:
        o = episode.observation_at(t)
        if not queue:
            chunk = own.infer(o)["actions"]
            if ens is not None:
                chunk = ens.update(chunk)
            queue = list(chunk[:replan])
        elif ens is not None:
            ens.observe()
        out.append(queue.pop(0))
        t += 1
        if success_step is not None and t >= success_step:
            break
        if queue:
            own.observe(episode.observation_at(t))
    return np.stack(out)


def test_client_loop_drives_a_served_policy_with_openpi_client(served_tiny, tmp_path):
    root, episode, server = served_tiny
    try:
        python = ensure_client_venv()
    except (RuntimeError, subprocess.SubprocessError) as e:
        pytest.fail(str(e))
    frames = tmp_path / "frames.npz"
    np.savez(frames, **standin_frames(episode, 12))
    plan = [{"seed": 0, "replan_interval": 3, "ensemble_decay": None, "max_steps": 8, "success_step": None},
            {"seed": 1, "replan_interval": 2, "ensemble_decay": 0.5, "max_steps": 9, "success_step": 5}]
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    cmd = [str(python), str(ROOT / "tests" / "aloha_client_driver.py"), "--port", str(server.port), "--frames",
           str(frames), "--plan", str(tmp_path / "plan.json"), "--out", str(tmp_path / "out.json")]
    run = subprocess.run(cmd, env=client_env(), capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads((tmp_path / "out.json").read_text())
    own = load_policy(root).fork()  # the connection's twin: episode 2 continues its noise counter
    first, second = result["episodes"]
    assert (first["success"], first["steps"], first["infer_calls"], first["max_reward"]) == (False, 8, 3, 1.0)
    assert (second["success"], second["steps"], second["infer_calls"], second["max_reward"]) == (True, 5, 3, 4.0)
    want = expected_actions(own, episode, replan=3, decay=None, steps=8, success_step=None)
    np.testing.assert_allclose(np.asarray(first["actions"]), want, rtol=1e-6, atol=1e-6)
    want = expected_actions(own, episode, replan=2, decay=0.5, steps=9, success_step=5)
    np.testing.assert_allclose(np.asarray(second["actions"]), want, rtol=1e-5, atol=1e-5)
    twin = load_policy(root).fork()
    expected_actions(twin, episode, replan=3, decay=None, steps=8, success_step=None)  # the same noise counter
    plain = expected_actions(twin, episode, replan=2, decay=None, steps=9, success_step=5)
    np.testing.assert_allclose(np.asarray(second["actions"])[:2], plain[:2], rtol=1e-5, atol=1e-5)  # one chunk only
    assert not np.allclose(np.asarray(second["actions"])[2:], plain[2:], atol=1e-4)  # ensembling moved the targets


def test_wilson_interval_and_summary():
    import eval as aloha_eval  # the example's module (numpy only at import)

    assert aloha_eval.wilson95(0, 0) == [0.0, 1.0]
    lo, hi = aloha_eval.wilson95(43, 50)
    assert round(lo, 4) == 0.7381 and round(hi, 4) == 0.9305
    assert aloha_eval.wilson95(50, 50)[1] == 1.0 and round(aloha_eval.wilson95(50, 50)[0], 4) == 0.9287
    s = aloha_eval.summary([{"success": True}, {"success": False}, {"success": True}, {"success": True}])
    assert (s["successes"], s["episodes"], s["success_rate"]) == (3, 4, 0.75)
    assert "gym_aloha" not in sys.modules and "dm_control" not in sys.modules and "openpi_client" not in sys.modules
