"""Writes a LeRobot dataset (format v2.1) in the schema of LeRobot's `aloha_sim_*_scripted` datasets.

Plain numpy, pyarrow and PyAV: no simulator, no `lerobot` package, so tests run it on arrays.

Layout (LeRobot codebase_version v2.1: one parquet file and one mp4 per camera per episode):

    meta/info.json            fps 50, robot_type "aloha", the features below, file patterns
    meta/episodes.jsonl       {"episode_index", "tasks": [text], "length"} per episode
    meta/tasks.jsonl          {"task_index": 0, "task": text}
    meta/episodes_stats.jsonl {"episode_index", "stats": {feature: {min, max, mean, std, count}}}
    data/chunk-000/episode_{i:06d}.parquet
    videos/chunk-000/{video_key}/episode_{i:06d}.mp4

Features, as the public datasets have them (names, dtypes, shapes; `observation.images.top` a video):

    observation.images.top    video [H, W, 3] (480 x 640 in the public datasets)
    observation.state         float32 [14]  {"motors": left_waist .. right_gripper}
    action                    float32 [14]  the same names
    episode_index, frame_index, index, task_index   int64 [1];  timestamp float32 [1];  next.done bool [1]

and, with `extras=True`, this example's additions (absent from the public datasets):

    observation.images.left_wrist, observation.images.right_wrist   video [H, W, 3]
    observation.ft            float32 [12]  force xyz, torque xyz at the left then the right gripper mount
    observation.effort        float32 [14]  actuator forces of the 14 commanded joints
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Mapping

import numpy as np

CODEBASE_VERSION = "v2.1"
FPS = 50
CHUNKS_SIZE = 1000
MOTORS = tuple(f"{arm}_{j}" for arm in ("left", "right") for j in
               ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"))
FT_NAMES = tuple(f"{arm}_{k}{a}" for arm in ("left", "right") for k in ("force_", "torque_") for a in "xyz")
TASK_TEXT = {"insertion": "Insert the peg into the socket.",
             "transfer_cube": "Pick up the cube with the right arm and transfer it to the left arm."}
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
CODECS = {"h264": ("libx264", {"g": "2", "crf": "18", "preset": "veryfast"}),
          "av1": ("libsvtav1", {"g": "2", "crf": "30", "preset": "10"})}
INDEX_FEATURES = {"episode_index": "int64", "frame_index": "int64", "timestamp": "float32", "next.done": "bool",
                  "index": "int64", "task_index": "int64"}


def _video_feature(h: int, w: int, codec: str) -> dict:
    return {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channel"],
            "info": {"video.fps": float(FPS), "video.height": h, "video.width": w, "video.channels": 3,
                     "video.codec": codec, "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "has_audio": False}}


def features(image_size: tuple[int, int] = (480, 640), *, extras: bool = True, codec: str = "h264") -> dict:
    """The `features` of meta/info.json, in the public datasets' order, this example's extras after `action`."""
    h, w = image_size
    out = {"observation.images.top": _video_feature(h, w, codec),
           "observation.state": {"dtype": "float32", "shape": [14], "names": {"motors": list(MOTORS)}},
           "action": {"dtype": "float32", "shape": [14], "names": {"motors": list(MOTORS)}}}
    if extras:
        out["observation.images.left_wrist"] = _video_feature(h, w, codec)
        out["observation.images.right_wrist"] = _video_feature(h, w, codec)
        out["observation.ft"] = {"dtype": "float32", "shape": [12], "names": {"axes": list(FT_NAMES)}}
        out["observation.effort"] = {"dtype": "float32", "shape": [14], "names": {"motors": list(MOTORS)}}
    for name, dtype in INDEX_FEATURES.items():
        out[name] = {"dtype": dtype, "shape": [1], "names": None}
    return out


def encode_video(path: pathlib.Path, frames: np.ndarray, fps: int = FPS, codec: str = "h264") -> None:
    """uint8[T, H, W, 3] -> an mp4 at `fps` (frame i at i / fps s; a keyframe every 2 frames, as LeRobot's)."""
    import av

    lib, options = CODECS[codec]
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(lib, rate=fps, options=dict(options))
        stream.height, stream.width = frames.shape[1:3]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")))
        container.mux(stream.encode())


def _stats(x: np.ndarray, image: bool = False) -> dict:
    """LeRobot's per-episode stats: per channel min/max/mean/std (images: of pixels in [0, 1], shape [3, 1, 1])."""
    if image:
        x = x[:: max(1, len(x) // 100)].astype(np.float64) / 255.0  # a subsample of frames, as LeRobot's
        axes, shape = (0, 1, 2), (3, 1, 1)
    else:
        x = x.astype(np.float64).reshape(len(x), -1)
        axes, shape = (0,), (x.shape[1],)
    return {"min": x.min(axes).reshape(shape).tolist(), "max": x.max(axes).reshape(shape).tolist(),
            "mean": x.mean(axes).reshape(shape).tolist(), "std": x.std(axes).reshape(shape).tolist(),
            "count": [int(len(x))]}


def _jsonl(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class LeRobotWriter:
    """`add_episode(frames)` per episode, then `finalize()` writes the meta files.

    `frames` maps feature names to per-frame arrays of equal length T: `observation.state` and `action`
    float[T, 14], with extras `observation.ft` float[T, 12] and `observation.effort` float[T, 14], and every
    video feature uint8[T, H, W, 3]. `resume=True` appends to the dataset at `root` (same features)."""

    def __init__(self, root: str | pathlib.Path, task: str, *, image_size: tuple[int, int] = (480, 640),
                 extras: bool = True, codec: str = "h264", resume: bool = False):
        self.root = pathlib.Path(root)
        self.task_text = TASK_TEXT[task]
        self.image_size, self.codec = tuple(image_size), codec
        self.features = features(self.image_size, extras=extras, codec=codec)
        self.episodes: list[dict] = []
        self.frames = 0
        meta = self.root / "meta"
        if (meta / "info.json").exists():
            if not resume:
                raise FileExistsError(f"{self.root} already holds a dataset (meta/info.json)")
            info = json.loads((meta / "info.json").read_text())
            if info["features"] != self.features:
                raise ValueError(f"{self.root}: its features differ from this writer's (another image size or codec?)")
            stats = {int(r["episode_index"]): r["stats"] for r in _jsonl(meta / "episodes_stats.jsonl")}
            self.episodes = [r | {"stats": stats[int(r["episode_index"])]} for r in _jsonl(meta / "episodes.jsonl")]
            self.frames = int(info["total_frames"])

    @property
    def video_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f["dtype"] == "video"]

    def add_episode(self, frames: Mapping[str, np.ndarray]) -> int:
        import pyarrow as pa
        import pyarrow.parquet as pq

        ep = len(self.episodes)
        wanted = [k for k in self.features if k not in INDEX_FEATURES]
        missing = sorted(set(wanted) - set(frames))
        if missing:
            raise KeyError(f"episode {ep}: missing features {missing}")
        n = len(frames["action"])
        for k in wanted:
            f, x = self.features[k], np.asarray(frames[k])
            want = (n, *f["shape"])
            if x.shape != want:
                raise ValueError(f"episode {ep}: {k} has shape {list(x.shape)}, expected {list(want)}")
            if f["dtype"] == "video" and x.dtype != np.uint8:
                raise ValueError(f"episode {ep}: {k} must be uint8, got {x.dtype}")
        chunk = ep // CHUNKS_SIZE
        columns = {}
        for k in wanted:
            if self.features[k]["dtype"] == "video":
                encode_video(self.root / VIDEO_PATH.format(episode_chunk=chunk, video_key=k, episode_index=ep),
                             np.asarray(frames[k]), codec=self.codec)
            else:
                x = np.asarray(frames[k], np.float32)
                offsets = pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32))
                columns[k] = pa.ListArray.from_arrays(offsets, pa.array(x.reshape(-1)))  # list<float>, as LeRobot's
        index = {"episode_index": np.full(n, ep, np.int64), "frame_index": np.arange(n, dtype=np.int64),
                 "timestamp": (np.arange(n) / FPS).astype(np.float32), "next.done": np.arange(n) == n - 1,
                 "index": self.frames + np.arange(n, dtype=np.int64), "task_index": np.zeros(n, np.int64)}
        columns |= {k: pa.array(v) for k, v in index.items()}
        path = self.root / DATA_PATH.format(episode_chunk=chunk, episode_index=ep)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        stats = {k: _stats(np.asarray(frames[k]), image=self.features[k]["dtype"] == "video") for k in wanted}
        stats |= {k: _stats(np.asarray(v)) for k, v in index.items()}
        self.episodes.append({"episode_index": ep, "tasks": [self.task_text], "length": n, "stats": stats})
        self.frames += n
        return ep

    def finalize(self) -> pathlib.Path:
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        n = len(self.episodes)
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": "aloha", "total_episodes": n,
                "total_frames": self.frames, "total_tasks": 1, "total_videos": n * len(self.video_keys),
                "total_chunks": (n - 1) // CHUNKS_SIZE + 1 if n else 0, "chunks_size": CHUNKS_SIZE, "fps": FPS,
                "splits": {"train": f"0:{n}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
                "features": self.features}
        (meta / "info.json").write_text(json.dumps(info, indent=4))
        (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": self.task_text}) + "\n")
        (meta / "episodes.jsonl").write_text("".join(
            json.dumps({k: e[k] for k in ("episode_index", "tasks", "length")}) + "\n" for e in self.episodes))
        (meta / "episodes_stats.jsonl").write_text("".join(
            json.dumps({"episode_index": e["episode_index"], "stats": e["stats"]}) + "\n" for e in self.episodes))
        return self.root
