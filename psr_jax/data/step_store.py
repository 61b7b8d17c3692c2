"""The per-step store beside a dataset's RLDS episodes: one step's camera frames per record.

A tfds record is a whole RLDS episode: reading one step's cameras from it reads (and parses) every
image of the episode, so a shuffled loader over hundreds of long episodes would re-read whole episodes
for every window. `write_dataset` therefore also writes, beside the episodes (which stay complete and
readable by tfds as before),

    out_dir/steps/<split>-images.array_record    record offset(e) + t: the frames of step t of episode e
    out_dir/steps/<split>-sensors.array_record   record e: episode e without images (npz bytes: ft,
                                                 joint_state, joint_effort, action, reward, RLDS flags,
                                                 language_instruction)

where offset(e) is the sum of `num_steps` of the split's earlier episodes (manifest order), and records
the layout under the manifest key `step_store`. Both files are array_record with group_size 1, so one
record is one seek and one read. An images record is

    uint32 number of cameras C, uint32[C] byte lengths, then the C frames (manifest `spec.cameras` order)

each frame uint8[H, W, 3] stored with encoding "up-zlib" (PNG's "Up" filter, row r minus row r - 1 mod
256, then zlib level 1: camera frames are smooth along columns, so the differences are small; measured
on camera-like 224 px frames: 67 % of raw in 4.6 ms, decoded in 1.9 ms, against 96 % for zlib of the
raw pixels and 62 % / 4.0 ms decode for PNG through Pillow) or "raw" (uncompressed). A loader keeps the sensor records (small) in memory
and reads one images record per window: start-up (index, norm stats, tokenizer training) reads no image.

`psr data migrate DIR` adds the store to a dataset written before it (`migrate`); without it the loader
reads whole episodes, as before, and warns.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import shutil
import struct
import threading
import uuid
import zlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from jaxtyping import UInt8

from psr_jax.data.episode import Episode, EpisodeSpec

STORE_DIR = "steps"
STORE_VERSION = 1
MANIFEST_KEY = "step_store"
ENCODINGS = ("up-zlib", "raw")
_ZLIB_LEVEL = 1
_WRITE_OPTIONS = "group_size:1,uncompressed"  # frames are compressed already; one record per chunk
_SENSOR_KEYS = ("ft", "joint_state", "joint_effort", "action", "reward", "is_first", "is_last", "is_terminal")


def images_file(split: str) -> str:
    return f"{STORE_DIR}/{split}-images.array_record"


def sensors_file(split: str) -> str:
    return f"{STORE_DIR}/{split}-sensors.array_record"


def encode_frames(frames: Sequence[np.ndarray], encoding: str) -> bytes:
    """One images record (see the module docstring)."""
    if encoding == "up-zlib":
        blobs = [zlib.compress(np.diff(f, axis=0, prepend=np.zeros_like(f[:1])).tobytes(), _ZLIB_LEVEL)
                 for f in (np.asarray(f, np.uint8) for f in frames)]  # uint8 differences wrap mod 256
    else:
        blobs = [np.ascontiguousarray(f, np.uint8).tobytes() for f in frames]
    return struct.pack(f"<I{len(blobs)}I", len(blobs), *(len(b) for b in blobs)) + b"".join(blobs)


def decode_frames(record: bytes, cameras: Sequence[str], image_size: tuple[int, int],
                  encoding: str) -> dict[str, UInt8[np.ndarray, "h w 3"]]:
    (n,) = struct.unpack_from("<I", record, 0)
    if n != len(cameras):
        raise ValueError(f"step record holds {n} frames, the manifest names {len(cameras)} cameras")
    lengths = struct.unpack_from(f"<{n}I", record, 4)
    pos, out = 4 + 4 * n, {}
    for cam, length in zip(cameras, lengths, strict=True):
        blob = record[pos:pos + length]
        pos += length
        if encoding == "up-zlib":  # undo the Up filter: cumulative sum down the rows, mod 256
            diff = np.frombuffer(zlib.decompress(blob), np.uint8).reshape(*image_size, 3)
            out[cam] = np.cumsum(diff, axis=0, dtype=np.uint8)
        else:
            out[cam] = np.frombuffer(blob, np.uint8).reshape(*image_size, 3)
    return out


def _encode_sensors(ep: Episode) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, language_instruction=np.asarray(ep.language_instruction), **{k: getattr(ep, k) for k in _SENSOR_KEYS})
    return buf.getvalue()


class StepStoreWriter:
    """Appends episodes, split by split, to the store under `root` (the dataset directory being written)."""

    def __init__(self, root: str | os.PathLike, cameras: Sequence[str], encoding: str = "up-zlib"):
        from array_record.python.array_record_module import ArrayRecordWriter

        if encoding not in ENCODINGS:
            raise ValueError(f"step store encoding must be one of {list(ENCODINGS)}, got {encoding!r}")
        self._writer_cls = ArrayRecordWriter
        self.root, self.cameras, self.encoding = pathlib.Path(root), tuple(cameras), encoding
        (self.root / STORE_DIR).mkdir(parents=True, exist_ok=True)
        self._writers: dict[str, tuple[Any, Any]] = {}
        self._counts: dict[str, dict[str, int]] = {}

    def add(self, split: str, ep: Episode) -> None:
        if split not in self._writers:
            self._writers[split] = (self._writer_cls(str(self.root / images_file(split)), _WRITE_OPTIONS),
                                    self._writer_cls(str(self.root / sensors_file(split)), _WRITE_OPTIONS))
            self._counts[split] = {"episodes": 0, "steps": 0}
        images, sensors = self._writers[split]
        for t in range(ep.num_steps):
            images.write(encode_frames([ep.images[c][t] for c in self.cameras], self.encoding))
        sensors.write(_encode_sensors(ep))
        self._counts[split]["episodes"] += 1
        self._counts[split]["steps"] += ep.num_steps

    def close(self) -> dict[str, Any]:
        """Closes the files; returns the manifest entry (`MANIFEST_KEY`)."""
        for images, sensors in self._writers.values():
            images.close()
            sensors.close()
        self._writers = {}
        return {"version": STORE_VERSION, "encoding": self.encoding, "cameras": list(self.cameras),
                "splits": {s: {"images": images_file(s), "sensors": sensors_file(s), **c} for s, c in self._counts.items()}}


class StepStore:
    """Reads a dataset's store: `sensors(split, e)` (arrays) and `frames(split, e, t)` (one step's cameras).

    Reads are thread-safe (the loader's worker threads share one reader per file). `image_reads`, when a
    list, records every (split, e, t) whose frames are read (tests instrument the reads with it).
    """

    def __init__(self, root: str | os.PathLike, entry: Mapping[str, Any], spec: EpisodeSpec,
                 num_steps: Mapping[str, Sequence[int]]):
        if entry.get("version") != STORE_VERSION or entry.get("encoding") not in ENCODINGS:
            raise ValueError(f"unsupported step store {dict(entry)} (expected version {STORE_VERSION})")
        self.root, self.entry, self.spec = pathlib.Path(root), entry, spec
        self.cameras = tuple(entry["cameras"])
        self._offsets = {s: np.concatenate([[0], np.cumsum(np.asarray(n, np.int64))]) for s, n in num_steps.items()}
        self._readers: dict[str, Any] = {}
        self._lock = threading.Lock()  # the loader's worker threads open the readers lazily
        self.image_reads: list[tuple[str, int, int]] | None = None

    def _reader(self, rel: str) -> Any:
        with self._lock:
            if rel not in self._readers:
                from array_record.python.array_record_module import ArrayRecordReader

                path = self.root / rel
                if not path.is_file():
                    raise FileNotFoundError(f"{path}: step store file missing (re-create it with `psr data migrate {self.root}`)")
                # One positional read per record (pread: safe to share between threads), no read-ahead.
                self._readers[rel] = ArrayRecordReader(str(path), "readahead_buffer_size:0")
            return self._readers[rel]

    def _split_entry(self, split: str) -> Mapping[str, Any]:
        try:
            return self.entry["splits"][split]
        except KeyError:
            raise KeyError(f"step store has no split {split!r}") from None

    def sensors(self, split: str, episode: int) -> dict[str, Any]:
        raw = self._reader(self._split_entry(split)["sensors"]).read([episode])[0]
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            out: dict[str, Any] = {k: z[k] for k in _SENSOR_KEYS}
            out["language_instruction"] = str(z["language_instruction"])
        return out

    def frames(self, split: str, episode: int, t: int) -> dict[str, UInt8[np.ndarray, "h w 3"]]:
        offsets = self._offsets[split]
        if not 0 <= t < offsets[episode + 1] - offsets[episode]:
            raise IndexError(f"{split}[{episode}]: step {t} outside the episode's {offsets[episode + 1] - offsets[episode]} steps")
        if self.image_reads is not None:
            self.image_reads.append((split, episode, t))
        raw = self._reader(self._split_entry(split)["images"]).read([int(offsets[episode] + t)])[0]
        return decode_frames(raw, self.cameras, self.spec.image_size, self.entry["encoding"])


def sensor_episode(arrays: Mapping[str, Any], meta: Mapping[str, Any], *, name: str, spec: EpisodeSpec) -> Episode:
    """A validated `Episode` without images (`images` is empty) from a sensors record and its manifest row."""
    ep = Episode(images={}, **{k: arrays[k] for k in _SENSOR_KEYS}, language_instruction=arrays["language_instruction"],
                 task=meta["task"], seed=int(meta["seed"]), success=bool(meta["success"]), name=name)
    return ep.validate(EpisodeSpec(cameras=(), ft_channels=spec.ft_channels, joint_dim=spec.joint_dim,
                                   effort_channels=spec.effort_channels, action_dim=spec.action_dim))


def migrate(path: str | os.PathLike, episodes: Iterable[tuple[str, Episode]], manifest: Mapping[str, Any],
            manifest_file: pathlib.Path) -> dict[str, Any]:
    """Writes the store of an existing dataset from its episodes (split, Episode), then the manifest.

    Atomic: the store is written into a hidden sibling of `steps/`, renamed into place, and the manifest
    replaced (write + rename) last; an error leaves the dataset as it was.
    """
    root = pathlib.Path(path)
    tmp = root / f".{STORE_DIR}.partial-{uuid.uuid4().hex[:8]}"
    try:
        writer = StepStoreWriter(tmp, manifest["spec"]["cameras"],
                                 "up-zlib" if manifest.get("image_encoding", "zlib") == "zlib" else "raw")
        for split, ep in episodes:
            writer.add(split, ep)
        entry = writer.close()
        if (root / STORE_DIR).exists():
            shutil.rmtree(root / STORE_DIR)
        os.rename(tmp / STORE_DIR, root / STORE_DIR)
        new = {**manifest, MANIFEST_KEY: entry}
        part = manifest_file.with_name(f".{manifest_file.name}.partial")
        part.write_text(json.dumps(new, indent=2))
        os.replace(part, manifest_file)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return entry
