"""Reads foreign RLDS datasets (Open-X, DROID, ...) for import: `tfds.builder_from_directory`, any keys.

tfrecord datasets go through tf.data (TensorFlow, the `tf` extra); array_record ones through tfds's data
source (no TensorFlow). Each episode's steps are stacked along time on the TensorFlow side (one
`batch` of the whole nested steps dataset), so an episode costs one decode, and episodes stream one at a
time. Keys are '/'-joined paths inside a step ("observation/force", "action", "language_instruction");
"episode_metadata/..." reaches per-episode values.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from psr_jax.data.rlds import DatasetError, _require_tensorflow
from psr_jax.data.source import SourceEpisode


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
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
        self.file_format = json.loads(info.read_text()).get("fileFormat", "tfrecord")
        if self.file_format != "array_record":
            _require_tensorflow("read tfrecord RLDS datasets")
        import tensorflow_datasets as tfds

        self.builder = tfds.builder_from_directory(self.path)
        names = list(self.builder.info.splits)
        self.splits = [split] if split else sorted(names, key=lambda s: (s != "train", s))
        unknown = [s for s in self.splits if s not in names]
        if unknown:
            raise DatasetError(f"{self.path}: no split {unknown[0]!r}; splits: {names}")

    def __len__(self) -> int:
        return sum(self.builder.info.splits[s].num_examples for s in self.splits)

    def episodes(self) -> Iterator[SourceEpisode]:
        index = 0
        for split in self.splits:
            for i, values in enumerate(self._records(split)):
                steps = {k[len("steps/"):]: v for k, v in values.items() if k.startswith("steps/")}
                n = int(next(iter(steps.values())).shape[0]) if steps else 0
                flat = {**steps, **{k: v for k, v in values.items() if not k.startswith("steps/")}}
                yield SourceEpisode(index=index, name=f"{split}[{i}]", num_steps=n, keys=set(flat),
                                    fetch=flat.__getitem__)
                index += 1

    def _records(self, split: str) -> Iterator[dict[str, Any]]:
        if self.file_format == "array_record":
            src = self.builder.as_data_source(split=split)
            for i in range(len(src)):
                rec = src[i]
                steps = rec["steps"]
                rows = [steps[j] for j in range(len(steps))]
                stacked = {k: np.stack([np.asarray(_flatten(r)[k]) for r in rows]) for k in _flatten(rows[0])} if rows else {}
                yield {**{f"steps/{k}": v for k, v in stacked.items()},
                       **{k: np.asarray(v) for k, v in _flatten({kk: vv for kk, vv in rec.items() if kk != "steps"}).items()}}
            return
        import tensorflow as tf
        import tensorflow_datasets as tfds

        ds = self.builder.as_dataset(split=split, shuffle_files=False)

        def stack_steps(ep: Mapping[str, Any]) -> dict[str, Any]:
            out = {k: v for k, v in ep.items() if k != "steps"}
            out["steps"] = ep["steps"].batch(2**31 - 1).get_single_element()
            return out

        ds = ds.map(stack_steps, num_parallel_calls=1, deterministic=True).prefetch(1)
        del tf
        for ep in tfds.as_numpy(ds):
            yield _flatten(ep)
