"""Reads LeRobot datasets (v2.0 / v2.1 and v3.0 layouts) without torch or the `lerobot` package.

Layouts (`meta/info.json` names the version in `codebase_version` and the file patterns):

    v2.x  meta/info.json, meta/episodes.jsonl ({"episode_index", "tasks", "length"}), meta/tasks.jsonl
          data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet           one file per episode
          videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4
    v3.0  meta/info.json, meta/tasks.parquet, meta/episodes/chunk-*/file-*.parquet (one row per episode:
          its data file, its row range dataset_from_index..dataset_to_index, and per video key the file
          and the [from_timestamp, to_timestamp) segment of that file)
          data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet                    many episodes per file
          videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4

Frames are parquet rows (pyarrow): vector features are list columns, `timestamp` is seconds from the
episode start, `task_index` points into the task table. Video features are decoded with PyAV at the
frames' timestamps (from_timestamp + timestamp in v3; a frame farther than half a frame period from the
timestamp asked for is an error); "image" features are PNG/JPEG bytes in the parquet (Pillow).

Streaming: episodes are read one at a time, only the mapped columns and videos, and v3's shared data files
are read by row range (row groups outside the episode are skipped), so memory is bounded by one episode
(plus one parquet row group).
"""

from __future__ import annotations

import io
import json
import os
import pathlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from psr_jax.data.source import SourceEpisode, SourceFileError

SUPPORTED = ("v2.0", "v2.1", "v3.0")


class LeRobotError(ValueError):
    """A directory that is not a readable LeRobot dataset (the message names the file)."""


class LeRobotDataset:
    """The metadata of a LeRobot dataset root; `episodes()` yields `SourceEpisode`s in episode order."""

    def __init__(self, root: str | os.PathLike):
        self.root = pathlib.Path(root)
        info_file = self.root / "meta" / "info.json"
        if not info_file.is_file():
            raise LeRobotError(f"{self.root}: not a LeRobot dataset (no meta/info.json)")
        self.info = json.loads(info_file.read_text())
        self.version = str(self.info.get("codebase_version", "?"))
        if self.version not in SUPPORTED:
            raise LeRobotError(f"{info_file}: codebase_version {self.version!r} is not supported (supported: {list(SUPPORTED)})")
        self.fps = float(self.info["fps"])
        self.features: dict[str, Any] = self.info["features"]
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.image_keys = [k for k, f in self.features.items() if f.get("dtype") == "image"]
        self.tasks = self._read_tasks()
        self._episodes = self._read_episodes()

    # ------------------------------------------------------------------ metadata

    def _read_tasks(self) -> dict[int, str]:
        if self.version.startswith("v2"):
            rows = _jsonl(self.root / "meta" / "tasks.jsonl")
            return {int(r["task_index"]): str(r["task"]) for r in rows}
        import pyarrow.parquet as pq

        table = pq.read_table(self.root / "meta" / "tasks.parquet")
        cols = table.column_names
        # lerobot writes a pandas frame indexed by the task text; the index lands as a column
        text_col = "task" if "task" in cols else next((c for c in cols if c != "task_index"), None)
        if text_col is None or "task_index" not in cols:
            raise LeRobotError(f"{self.root}/meta/tasks.parquet: expected columns task_index and the task text, got {cols}")
        return {int(i): str(t) for i, t in zip(table["task_index"].to_pylist(), table[text_col].to_pylist(), strict=True)}

    def _read_episodes(self) -> list[dict[str, Any]]:
        if self.version.startswith("v2"):
            rows = _jsonl(self.root / "meta" / "episodes.jsonl")
            return sorted(rows, key=lambda r: int(r["episode_index"]))
        import pyarrow.parquet as pq

        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise LeRobotError(f"{self.root}: no meta/episodes/chunk-*/file-*.parquet")
        rows: list[dict[str, Any]] = []
        for f in files:
            cols = [c for c in pq.read_schema(f).names if not c.startswith("stats/")]
            rows += pq.read_table(f, columns=cols).to_pylist()
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def __len__(self) -> int:
        return len(self._episodes)

    @property
    def keys(self) -> list[str]:
        return list(self.features)

    # ------------------------------------------------------------------ episodes

    def episodes(self) -> Iterator[SourceEpisode]:
        for row in self._episodes:
            try:
                yield self._episode(row)
            except SourceFileError as e:  # a missing or unreadable data file: this episode carries the error
                yield SourceEpisode(index=int(row["episode_index"]), name=e.episode, num_steps=0, keys=(),
                                    fetch=_unreadable, error=e)

    def _data_file(self, row: dict[str, Any]) -> pathlib.Path:
        ep = int(row["episode_index"])
        if self.version.startswith("v2"):
            chunk = ep // int(self.info.get("chunks_size", 1000))
            return self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)
        return self.root / self.info["data_path"].format(chunk_index=int(row["data/chunk_index"]),
                                                         file_index=int(row["data/file_index"]))

    def _video(self, row: dict[str, Any], key: str) -> tuple[pathlib.Path, float]:
        ep = int(row["episode_index"])
        if self.version.startswith("v2"):
            chunk = ep // int(self.info.get("chunks_size", 1000))
            return self.root / self.info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=ep), 0.0
        path = self.info["video_path"].format(video_key=key, chunk_index=int(row[f"videos/{key}/chunk_index"]),
                                              file_index=int(row[f"videos/{key}/file_index"]))
        return self.root / path, float(row[f"videos/{key}/from_timestamp"])

    def _episode(self, row: dict[str, Any]) -> SourceEpisode:
        ep = int(row["episode_index"])
        name = f"episode {ep}"
        data_file = self._data_file(row)
        if not data_file.is_file():
            raise SourceFileError(data_file, "data file not found", name)
        row_range = None if self.version.startswith("v2") else (int(row["dataset_from_index"]), int(row["dataset_to_index"]))
        frames = _read_rows(data_file, ["timestamp", "task_index"], row_range, ep, name)
        timestamps = np.asarray(frames["timestamp"].to_numpy(zero_copy_only=False), np.float64)
        task_ids = sorted(set(frames["task_index"].to_pylist())) if "task_index" in frames.column_names else []
        texts = [self.tasks.get(int(i), "") for i in task_ids]
        if not texts and row.get("tasks"):
            texts = [str(t) for t in row["tasks"]]
        n = len(timestamps)

        def fetch(key: str) -> np.ndarray:
            if key in self.video_keys:
                path, start = self._video(row, key)
                return decode_video(path, start + timestamps, 0.5 / self.fps, name=name, key=key)
            table = _read_rows(data_file, [key], row_range, ep, name)
            col = table[key]
            if key in self.image_keys:
                return np.stack([_decode_image(v) for v in col.to_pylist()])
            return _column(col, n)

        return SourceEpisode(index=ep, name=name, num_steps=n, keys=set(self.features), fetch=fetch,
                             timestamps=timestamps, task_text=" / ".join(texts) if len(texts) > 1 else (texts[0] if texts else None))


def _jsonl(path: pathlib.Path) -> list[dict[str, Any]]:
    if not path.is_file():
        raise LeRobotError(f"{path} not found")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _read_rows(path: pathlib.Path, columns: list[str], row_range: tuple[int, int] | None, episode: int,
               name: str = "?") -> Any:
    """The episode's rows of `columns` (v3: global `index` in [from, to), reading only overlapping row groups)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        have = pq.read_schema(path).names
        cols = [c for c in columns if c in have]
        if row_range is None:
            return pq.read_table(path, columns=cols)
        lo, hi = row_range
        table = pq.read_table(path, columns=[*cols, "index"], filters=[("index", ">=", lo), ("index", "<", hi)])
    except (pa.ArrowException, OSError) as e:  # truncated, corrupt, not parquet, unreadable
        raise SourceFileError(path, f"unreadable parquet file ({type(e).__name__}: {_first_line(e)})", name) from None
    if table.num_rows != hi - lo:
        raise LeRobotError(f"episode {episode}: {path} has {table.num_rows} rows in index [{lo}, {hi}), expected {hi - lo}")
    return table.select(cols)


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [""])[0]


def _unreadable(key: str) -> np.ndarray:
    raise KeyError(key)


def _column(col: Any, n: int) -> np.ndarray:
    import pyarrow as pa

    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    shape: list[int] = []
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        width = (len(col.flatten()) // len(col)) if len(col) else 0
        shape.append(width)
        col = col.flatten()
    values = col.to_numpy(zero_copy_only=False)
    return np.asarray(values).reshape(n, *shape)


def _decode_image(v: Any) -> np.ndarray:
    from PIL import Image

    data = v["bytes"] if isinstance(v, dict) else v
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"), np.uint8)


def decode_video(path: pathlib.Path, times: np.ndarray, tolerance: float, *, name: str, key: str) -> np.ndarray:
    """uint8[T, H, W, 3]: for each time (seconds into the file) the decoded frame whose timestamp is nearest.

    Seeks to the keyframe before the first time and decodes forward to the last, so a v3 file holding many
    episodes is decoded only over this episode's segment. Raises ValueError naming the step without a frame.
    """
    import av

    if not path.is_file():
        raise SourceFileError(path, f"video ({key!r}) not found", name)
    times = np.asarray(times, np.float64)
    out: list[np.ndarray | None] = [None] * len(times)
    best = np.full(len(times), np.inf)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            tb = float(stream.time_base)
            if times[0] > tolerance:
                container.seek(max(0, int((times[0] - tolerance) / tb)), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = frame.pts * tb
                if t > times[-1] + tolerance:
                    break
                i = int(np.searchsorted(times, t))
                for j in (i - 1, i):
                    if 0 <= j < len(times) and abs(t - times[j]) < best[j]:
                        best[j] = abs(t - times[j])
                        out[j] = frame.to_ndarray(format="rgb24")
    except (av.error.FFmpegError, OSError) as e:  # truncated, corrupt, not a video
        raise SourceFileError(path, f"unreadable video ({key!r}; {type(e).__name__}: {_first_line(e)})", name) from None
    missing = np.flatnonzero(best > tolerance)
    if missing.size:
        s = int(missing[0])
        raise VideoFrameError(s, f"no video frame within {tolerance:.4f} s of timestamp {times[s]:.4f} s in {path.name}")
    return np.stack(out)


class VideoFrameError(ValueError):
    def __init__(self, step: int, message: str):
        self.step = step
        super().__init__(message)
