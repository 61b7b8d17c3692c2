"""Reads foreign RLDS datasets (Open-X, DROID, ...) for import: any tfds builder directory, any keys, no TensorFlow.

A tfds RLDS dataset is shards of serialized `tf.train.Example` records, one per episode, described by
`dataset_info.json` / `features.json`. Records are read shard by shard, in split order ("train" first):
tfrecord shards through their framing (uint64 length, masked CRC32C of it, the bytes, masked CRC32C of
them; checked when `google_crc32c` is installed), array_record shards through `ArrayRecordReader`; each
record is parsed with tfds's numpy parser (`FeaturesDict`'s, the one `as_data_source` uses), so neither
format needs TensorFlow.

Only the mapped features are decoded: a record's features are parsed into raw values (bytes, flat
arrays), and a key is decoded (PNG / JPEG images through Pillow, encoded tensors, text) only when the
importer asks for it (`SourceEpisode.get`), so depth maps, optical flow and unmapped cameras of an
Open-X dataset are never decoded.

Keys are '/'-joined paths inside a step ("observation/force", "action", "language_instruction");
"episode_metadata/..." reaches per-episode values.

Bad files: a missing shard, a truncated or corrupt shard (framing, CRC or protobuf) is a
`SourceFileError` naming the file; the shard's episodes from the bad record on come out as episodes
carrying that error (as many as `dataset_info.json` lists for the shard), so that the importer stops
with one line, or, with --skip-bad-episodes, skips and counts them and goes on with the next shard.
"""

from __future__ import annotations

import json
import os
import pathlib
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np

from psr_jax.data.rlds import DatasetError
from psr_jax.data.source import SourceEpisode, SourceFileError

_MASK_DELTA = 0xA282EAD8


def _masked_crc(data: bytes, crc32c: Any) -> int:
    crc = crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def tfrecord_records(path: pathlib.Path) -> Iterator[bytes]:
    """The records of one tfrecord file; `SourceFileError` on a truncated or corrupt one."""
    try:
        import google_crc32c as crc32c
    except ImportError:  # the framing is still checked; the CRCs are not
        crc32c = None
    if not path.is_file():
        raise SourceFileError(path, "shard file missing")
    with path.open("rb") as f:
        n = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                raise SourceFileError(path, f"truncated tfrecord shard: record {n} has a {len(header)}-byte header (12 expected)")
            (length,) = struct.unpack("<Q", header[:8])
            if crc32c is not None and _masked_crc(header[:8], crc32c) != struct.unpack("<I", header[8:])[0]:
                raise SourceFileError(path, f"corrupt tfrecord shard: record {n}'s length fails its CRC")
            data, footer = f.read(length), f.read(4)
            if len(data) < length or len(footer) < 4:
                raise SourceFileError(path, f"truncated tfrecord shard: record {n} has {len(data)} of {length} bytes")
            if crc32c is not None and _masked_crc(data, crc32c) != struct.unpack("<I", footer)[0]:
                raise SourceFileError(path, f"corrupt tfrecord shard: record {n}'s data fails its CRC")
            yield data
            n += 1


def array_record_records(path: pathlib.Path) -> Iterator[bytes]:
    from array_record.python.array_record_module import ArrayRecordReader

    if not path.is_file():
        raise SourceFileError(path, "shard file missing")
    try:
        reader = ArrayRecordReader(str(path), "readahead_buffer_size:0")
        n = reader.num_records()
    except Exception as e:  # noqa: BLE001  (the C++ reader raises RuntimeError / ValueError / OSError)
        raise SourceFileError(path, f"unreadable array_record shard ({type(e).__name__}: {e})") from None
    try:
        for i in range(n):
            try:
                (rec,) = reader.read([i])
            except Exception as e:  # noqa: BLE001
                raise SourceFileError(path, f"corrupt array_record shard: record {i} ({type(e).__name__}: {e})") from None
            yield rec
    finally:
        reader.close()


def _feature(features: Any, path: str) -> Any:
    """The tfds feature at a '/'-joined path ("steps/observation/image"), through `Dataset` levels."""
    node = features
    for part in path.split("/"):
        node = getattr(node, "feature", node)  # a tfds.features.Dataset: its per-step FeaturesDict
        node = node[part]
    return node


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flatten(v, f"{prefix}{k}/")
        else:
            out[f"{prefix}{k}"] = v
    return out


class RLDSSource:
    """A tfds builder directory; `episodes()` yields every split's episodes ("train" first)."""

    def __init__(self, path: str | os.PathLike, split: str | None = None):
        self.path = pathlib.Path(path)
        info = self.path / "dataset_info.json"
        if not info.is_file():
            raise DatasetError(f"{self.path}: not a tfds/RLDS dataset directory (no dataset_info.json)")
        try:
            self.file_format = json.loads(info.read_text()).get("fileFormat", "tfrecord")
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{info}: not valid JSON ({e})") from None
        if self.file_format not in ("tfrecord", "array_record"):
            raise DatasetError(f"{self.path}: file format {self.file_format!r} is not supported (tfrecord, array_record)")
        import tensorflow_datasets as tfds

        try:
            self.builder = tfds.builder_from_directory(self.path)
            self.features = self.builder.info.features
        except Exception as e:  # noqa: BLE001  (tfds raises many kinds on a bad features.json)
            raise DatasetError(f"{self.path}: unreadable tfds metadata ({type(e).__name__}: {e})") from None
        names = list(self.builder.info.splits)
        self.splits = [split] if split else sorted(names, key=lambda s: (s != "train", s))
        unknown = [s for s in self.splits if s not in names]
        if unknown:
            raise DatasetError(f"{self.path}: no split {unknown[0]!r}; splits: {names}")
        self.decoded: set[str] = set()  # every key decoded so far (docs/tests: only the mapped ones)

    def __len__(self) -> int:
        return sum(self.builder.info.splits[s].num_examples for s in self.splits)

    def _shards(self, split: str) -> list[tuple[pathlib.Path, int]]:
        info = self.builder.info.splits[split]
        return [(pathlib.Path(p), int(n)) for p, n in zip(info.filepaths, info.shard_lengths, strict=True)]

    def episodes(self) -> Iterator[SourceEpisode]:
        index = 0
        read = tfrecord_records if self.file_format == "tfrecord" else array_record_records
        for split in self.splits:
            i = 0
            for path, expected in self._shards(split):
                got = 0
                try:
                    for raw in read(path):
                        yield self._episode(raw, index, f"{split}[{i}]", path)
                        index, i, got = index + 1, i + 1, got + 1
                except SourceFileError as e:
                    # The rest of this shard is lost; each of its episodes carries the error (at least one).
                    for _ in range(max(expected - got, 1)):
                        yield SourceEpisode(index=index, name=f"{split}[{i}]", num_steps=0, keys=(), fetch=_unreadable,
                                            error=SourceFileError(e.path, str(e).split(": ", 1)[1], f"{split}[{i}]"))
                        index, i = index + 1, i + 1

    def _episode(self, raw: bytes, index: int, name: str, path: pathlib.Path) -> SourceEpisode:
        try:
            flat = _flatten(self.features._example_parser_np.parse_example(raw))
        except Exception as e:  # noqa: BLE001  (protobuf DecodeError, a value of the wrong kind)
            return SourceEpisode(index=index, name=name, num_steps=0, keys=(), fetch=_unreadable,
                                 error=SourceFileError(path, f"corrupt record ({type(e).__name__}: {e})", name))
        steps = {k[len("steps/"):]: v for k, v in flat.items() if k.startswith("steps/")}
        n = len(next(iter(steps.values()))) if steps else 0
        keys = {*steps, *(k for k in flat if not k.startswith("steps/"))}

        def fetch(key: str) -> np.ndarray:
            self.decoded.add(key)
            per_step = key in steps
            feature = _feature(self.features, f"steps/{key}" if per_step else key)
            value = steps[key] if per_step else flat[key]
            try:
                if not per_step:
                    return np.asarray(feature.decode_example_np(value))
                return np.stack([np.asarray(feature.decode_example_np(v)) for v in value]) if n else np.zeros((0,))
            except Exception as e:  # noqa: BLE001  (a PNG / JPEG / zlib payload that does not decode)
                raise SourceFileError(path, f"key {key!r} does not decode ({type(e).__name__}: {e})", name) from None

        return SourceEpisode(index=index, name=name, num_steps=n, keys=keys, fetch=fetch)


def _unreadable(key: str) -> np.ndarray:
    raise KeyError(key)
