"""Episodes to and from RLDS datasets, through a tensorflow-datasets builder (no TensorFlow needed).

Layout of a dataset written by `write_dataset(out_dir, ...)` (a tfds "builder directory"):

    out_dir/dataset_info.json, features.json            tfds metadata (`tfds.builder_from_directory`)
    out_dir/<name>-train.array_record-XXXXX-of-YYYYY     training episodes, in arrival order
    out_dir/<name>-heldout.array_record-...              held-out episodes (absent if there are none)
    out_dir/steps/<split>-{images,sensors}.array_record   the per-step store (`step_store.py`): one step's
                                                         frames per record, episodes without images
    out_dir/psr_dataset.json                             the manifest: the split of every episode, the spec
    out_dir/norm_stats/<task>/norm_stats.json            openpi layout; training split of that task only,
                                                         plus `displacement_p{p}` per `displacement_horizons`
                                                         and `actions_delta_k{k}` per `delta_action_horizons`

The manifest also says how the actions are learned and which inputs count (`RLDSDataset` exposes them):
`delta_action_mask` bool[A_raw] (absent: all False, absolute targets; `delta_actions.py`), `action_space`
"joint" | "tcp_delta" (absent: "joint"), `input_channel_masks` {task: {ft, joint_state, joint_effort:
bool[C]}} (absent: every channel; a task's channel config, see `windowing.prepare_episode`).

Each record is one RLDS episode (`episode.py` lists the keys): `steps` is a `tfds.features.Dataset` of
per-step dicts, images are uint8 `Tensor` features (zlib-compressed bytes; `tfds.features.Image` cannot
encode without TensorFlow), `episode_metadata` holds task, seed and success. The array_record format
is the default because tfds reads and writes it without TensorFlow (`builder.as_data_source()`); episodes
come back as random-access records whose `steps` are indexed one by one (slicing them breaks).

Train / held-out split: per task, by whole episodes, decided while streaming (so the episodes can come
from a generator that is consumed once): the i-th episode of a task (0-based, arrival order) is held out
when round((i + 1) f) > round(i f) for the held-out fraction f, i.e. round(n f) of n episodes are held
out, spread evenly (f = 0.1: episodes 4, 14, 24, ...). `heldout_seeds` overrides this by seed.

Writing is atomic: everything goes to a hidden sibling directory that is renamed onto `out_dir` only
after the last byte is written; an exception (or Ctrl-C) in the episode iterator removes it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import pathlib
import re
import shutil
import uuid
import warnings
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping
from typing import Any

import numpy as np

from openpi_bridge.errors import ExpectedError
from openpi_bridge.norm_stats import NormStats, compute_norm_stats, load_norm_stats, save_norm_stats
from psr_jax.data.delta_actions import (
    DEFAULT_ACTION_SPACE,
    STORED_HORIZONS,
    check_action_space,
    chunk_deltas,
    compute_delta_stats,
    delta_key,
    resolve_mask,
)
from psr_jax.data.episode import Episode, EpisodeError, EpisodeSpec
from psr_jax.data.normalization import (
    NORM_KEYS,
    compute_displacement_stats,
    displacement_key,
    terminal_displacements,
)
from psr_jax.data.quantiles import TaskSketches
from psr_jax.data.step_store import MANIFEST_KEY as STEP_STORE_KEY
from psr_jax.data.step_store import STORE_DIR as STEP_STORE_DIR
from psr_jax.data.step_store import StepStore, StepStoreWriter, sensor_episode
from psr_jax.data.step_store import migrate as migrate_step_store

MANIFEST = "psr_dataset.json"
NORM_STATS_DIR = "norm_stats"
FORMAT_VERSION = 1
TRAIN, HELDOUT = "train", "heldout"
SPLITS: tuple[str, ...] = (TRAIN, HELDOUT)


class DatasetError(ExpectedError, ValueError):
    """A dataset directory that cannot be read (missing manifest, unknown split, TensorFlow needed, ...)."""


# ---------------------------------------------------------------------------------------------- splitting


def heldout_by_fraction(index_in_task: int, fraction: float) -> bool:
    """Whether the `index_in_task`-th episode of a task is held out (see the module docstring)."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"heldout_fraction must be in [0, 1), got {fraction}")
    # floor(x + 0.5): round half up, so that f = 0.1 holds out 1 of 5 episodes (Python's round() is banker's).
    target = lambda n: int(np.floor(n * fraction + 0.5))  # noqa: E731
    return target(index_in_task + 1) > target(index_in_task)


# ---------------------------------------------------------------------------------------------- writing


def _features(spec: EpisodeSpec, image_encoding: str) -> Any:
    import tensorflow_datasets as tfds

    tensor = tfds.features.Tensor
    enc = tfds.features.Encoding(image_encoding)
    h, w = spec.image_size
    observation = {cam: tensor(shape=(h, w, 3), dtype=np.uint8, encoding=enc) for cam in spec.cameras}
    observation |= {
        "ft": tensor(shape=(spec.ft_channels,), dtype=np.float32),
        "joint_state": tensor(shape=(spec.joint_dim,), dtype=np.float32),
        "joint_effort": tensor(shape=(spec.effort_channels,), dtype=np.float32),
    }
    # A stream the dataset lacks (an import without efforts) has 0 channels and is not stored: tfds cannot
    # parse zero-width tensors; `episode_from_record` puts the empty [T, 0] stream back.
    observation = {k: v for k, v in observation.items() if v.shape != (0,)}
    return tfds.features.FeaturesDict(
        {
            "steps": tfds.features.Dataset(
                {
                    "observation": observation,
                    "action": tensor(shape=(spec.action_dim,), dtype=np.float32),
                    "reward": tensor(shape=(), dtype=np.float32),
                    "is_first": tensor(shape=(), dtype=np.bool_),
                    "is_last": tensor(shape=(), dtype=np.bool_),
                    "is_terminal": tensor(shape=(), dtype=np.bool_),
                    "language_instruction": tfds.features.Text(),
                }
            ),
            "episode_metadata": {
                "task": tfds.features.Text(),
                "seed": tensor(shape=(), dtype=np.int64),
                "success": tensor(shape=(), dtype=np.bool_),
            },
        }
    )


def _record(ep: Episode) -> dict[str, Any]:
    """An Episode as the tfds example of one RLDS episode (per-step values stacked on the time axis)."""
    d = ep.to_dict()
    steps = dict(d["steps"])
    steps["observation"] = {k: np.ascontiguousarray(v, np.uint8 if v.dtype == np.uint8 else np.float32)
                            for k, v in steps["observation"].items() if v.shape[1:] != (0,)}
    for k in ("action", "reward"):
        steps[k] = np.asarray(steps[k], np.float32)
    steps["language_instruction"] = [ep.language_instruction] * ep.num_steps
    return {"steps": steps, "episode_metadata": d["episode_metadata"]}


class _Stream:
    """Consumes the episode iterator once, validating, splitting and collecting training statistics.

    The tfds builder asks for the train split's examples first and the held-out split's second; held-out
    episodes met while streaming the train split are spooled to `.npz` files in the temporary directory.
    """

    def __init__(self, episodes: Iterable[Any], spec: EpisodeSpec | None, fraction: float,
                 heldout_seeds: Collection[int] | None, spool: pathlib.Path, sketches: TaskSketches | None = None):
        self._it = iter(episodes)
        self.spec = spec
        self._fraction, self._seeds = fraction, None if heldout_seeds is None else {int(s) for s in heldout_seeds}
        self._spool = spool
        self._first: Episode | None = None
        self._heldout_files: list[pathlib.Path] = []
        self.entries: list[dict[str, Any]] = []  # manifest rows, in arrival order
        self.train_values: dict[str, dict[str, list[np.ndarray]]] = {}  # task -> stats key -> arrays
        self.sketches = sketches  # streaming norm stats instead of train_values (bounded memory)
        self.train_states: dict[str, list[np.ndarray]] = {}  # task -> joint states (displacement stats)
        self.displacement_horizons: tuple[int, ...] = ()  # sketched displacement stats for these p
        self.delta_action_horizons: tuple[int, ...] = ()  # sketched delta-action stats for these k
        self._per_task: dict[str, int] = {}
        self._n_split = {TRAIN: 0, HELDOUT: 0}
        self.store_root: pathlib.Path | None = None  # where the per-step store goes (`step_store.py`)
        self.store_encoding = "up-zlib"
        self._store: StepStoreWriter | None = None

    def _store_add(self, split: str, ep: Episode) -> None:
        if self.store_root is None:
            return
        if self._store is None:
            self._store = StepStoreWriter(self.store_root, self.spec.cameras, self.store_encoding)
        self._store.add(split, ep)

    def close_store(self) -> dict[str, Any] | None:
        return None if self._store is None else self._store.close()

    def peek_spec(self) -> EpisodeSpec:
        """Reads the first episode (the features need its shapes) and returns the dataset's spec."""
        if self._first is None:
            try:
                raw = next(self._it)
            except StopIteration:
                raise ValueError("write_dataset: the episode iterator yielded no episodes") from None
            self._first = self._coerce(raw, 0, self.spec)
            self.spec = EpisodeSpec.of(self._first, self.spec.cameras if self.spec else None)
        return self.spec

    def _coerce(self, raw: Any, i: int, spec: EpisodeSpec | None) -> Episode:
        """Validates the i-th episode of the stream; errors call it "#i (task, seed s)"."""
        if isinstance(raw, Episode):
            name = raw.name if raw.name != "?" else f"#{i} ({raw.task}, seed {raw.seed})"
            return dataclasses.replace(raw, name=name).validate(spec)
        name = f"#{i}"
        with contextlib.suppress(Exception):  # best effort: the metadata itself may be what is broken
            meta = raw["episode_metadata"]
            name = f"#{i} ({_decode_str(meta['task'])}, seed {int(meta['seed'])})"
        return Episode.from_dict(raw, name=name, spec=spec)

    def _episodes(self) -> Iterator[Episode]:
        spec = self.peek_spec()
        yield self._first
        for i, raw in enumerate(self._it, start=1):
            yield self._coerce(raw, i, spec)

    def train_examples(self) -> Iterator[tuple[int, dict[str, Any]]]:
        for ep in self._episodes():
            k = self._per_task.get(ep.task, 0)
            self._per_task[ep.task] = k + 1
            held = (ep.seed in self._seeds) if self._seeds is not None else heldout_by_fraction(k, self._fraction)
            split = HELDOUT if held else TRAIN
            self.entries.append({"split": split, "index": self._n_split[split], "task": ep.task, "seed": ep.seed,
                                 "success": ep.success, "num_steps": ep.num_steps, "name": ep.name})
            self._n_split[split] += 1
            if held:
                f = self._spool / f"{len(self._heldout_files):06d}.npz"
                np.savez(f, **_flatten(ep.to_dict()))
                self._heldout_files.append(f)
                continue
            self._store_add(TRAIN, ep)
            if self.sketches is not None:
                for field, key in NORM_KEYS.items():
                    self.sketches.add(ep.task, key, getattr(ep, field))
                for p in self.displacement_horizons:
                    if ep.num_steps > p:
                        self.sketches.add(ep.task, displacement_key(p), terminal_displacements(ep.joint_state, p))
                for k in self.delta_action_horizons:
                    self.sketches.add(ep.task, delta_key(k), chunk_deltas(ep.action, ep.joint_state, k))
                yield self._n_split[TRAIN] - 1, _record(ep)
                continue
            values = self.train_values.setdefault(ep.task, {k: [] for k in NORM_KEYS.values()})
            for field, key in NORM_KEYS.items():
                values[key].append(getattr(ep, field))
            self.train_states.setdefault(ep.task, []).append(np.asarray(ep.joint_state))
            yield self._n_split[TRAIN] - 1, _record(ep)
        if not self._n_split[TRAIN]:
            raise ValueError(f"write_dataset: every one of the {len(self.entries)} episodes is held out; "
                             "the train split (and the norm stats) need at least one")

    @property
    def num_heldout(self) -> int:
        return len(self._heldout_files)

    def heldout_examples(self) -> Iterator[tuple[int, dict[str, Any]]]:
        for i, f in enumerate(self._heldout_files):
            with np.load(f) as z:
                d = _unflatten({k: z[k] for k in z.files})
            ep = Episode.from_dict(d, name=f"heldout[{i}]", spec=self.spec)
            self._store_add(HELDOUT, ep)
            yield i, _record(ep)
            f.unlink()


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out |= _flatten(v, f"{prefix}{k}/")
        else:
            out[f"{prefix}{k}"] = np.asarray(v)
    return out


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for path, v in flat.items():
        *parents, leaf = path.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = v.item() if v.ndim == 0 else v
    return out


class _SplitsAfterTrain(dict):
    """The split generators: train first, then held-out only if streaming the train split spooled any.

    tfds builds the splits one after another, in `items()` order, each to the end before the next is
    asked for; tfds refuses an empty split, and whether the held-out split is empty is known only after
    the train split has consumed the episode stream.
    """

    def __init__(self, stream: _Stream):
        super().__init__({TRAIN: stream.train_examples(), HELDOUT: stream.heldout_examples()})
        self._stream = stream

    def items(self) -> Iterator[tuple[str, Any]]:  # type: ignore[override]
        yield TRAIN, self[TRAIN]
        if self._stream.num_heldout:
            yield HELDOUT, self[HELDOUT]


def _builder_class(name: str) -> type:
    import tensorflow_datasets as tfds

    class _RLDSBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
        VERSION = tfds.core.Version("1.0.0")
        RELEASE_NOTES = {"1.0.0": "psr-jax RLDS episodes"}
        # No source file / checksums to look up: tfds's lookup of them inspects the defining package with
        # `importlib_resources`, which is not installed and not needed for a generated dataset.
        code_path = None

        def __init__(self, *, stream: _Stream, image_encoding: str, **kwargs: Any):
            self._stream, self._image_encoding = stream, image_encoding
            super().__init__(**kwargs)

        def _info(self) -> Any:
            return tfds.core.DatasetInfo(
                builder=self,
                description="RLDS episodes with wrist F/T, joint state and joint effort (psr-jax).",
                features=_features(self._stream.peek_spec(), self._image_encoding),
                disable_shuffling=True,  # keep arrival order, so index i of a split is the manifest's row
            )

        def _split_generators(self, dl_manager: Any) -> dict[str, Any]:
            return _SplitsAfterTrain(self._stream)

        def _generate_examples(self) -> Any:  # required by the abstract base; the splits above are used
            raise NotImplementedError

    _RLDSBuilder.name = name
    return _RLDSBuilder


def _spec_json(spec: EpisodeSpec) -> dict[str, Any]:
    return {"cameras": list(spec.cameras), "ft_channels": spec.ft_channels, "joint_dim": spec.joint_dim,
            "effort_channels": spec.effort_channels, "action_dim": spec.action_dim, "image_size": list(spec.image_size)}


def _input_masks_json(masks: Mapping[str, Mapping[str, Collection[bool]]], spec: EpisodeSpec) -> dict[str, Any]:
    width = {"ft": spec.ft_channels, "joint_state": spec.joint_dim, "joint_effort": spec.effort_channels}
    out: dict[str, Any] = {}
    for task, per_field in masks.items():
        unknown = sorted(set(per_field) - set(width))
        if unknown:
            raise ValueError(f"input_channel_masks[{task!r}]: unknown streams {unknown}; expected some of {sorted(width)}")
        out[task] = {}
        for field, m in per_field.items():
            m = [bool(b) for b in m]
            if len(m) != width[field]:
                raise ValueError(f"input_channel_masks[{task!r}][{field!r}]: {len(m)} entries, the episodes have "
                                 f"{width[field]} channels")
            out[task][field] = m
    return out


def write_dataset(
    out_dir: str | os.PathLike,
    episodes: Iterable[Episode | Mapping[str, Any]],
    *,
    name: str,
    heldout_fraction: float = 0.1,
    heldout_seeds: Collection[int] | None = None,
    spec: EpisodeSpec | None = None,
    image_encoding: str = "zlib",
    file_format: str = "array_record",
    overwrite: bool = False,
    quantile_sketch_k: int | None = None,
    manifest_extra: Callable[[], Mapping[str, Any]] | None = None,
    displacement_horizons: Collection[int] = (30,),
    delta_action_mask: Collection[bool] | None = None,
    action_space: str = DEFAULT_ACTION_SPACE,
    input_channel_masks: Mapping[str, Mapping[str, Collection[bool]]] | None = None,
    delta_action_horizons: Collection[int] = STORED_HORIZONS,
) -> pathlib.Path:
    """Writes `episodes` (Episodes or their RLDS dicts, any iterable, consumed once) as an RLDS dataset.

    Args:
      out_dir: the dataset directory to create (must not exist unless `overwrite`).
      name: the tfds dataset name (snake_case), used in file names.
      heldout_fraction: per-task fraction of episodes held out (see the module docstring).
      heldout_seeds: if given, exactly the episodes with these seeds are held out (overrides the fraction).
      spec: what every episode must agree on; by default the first episode's shapes (and 12 F/T channels).
      image_encoding: "zlib" (default), "bytes" or "none" (tfds Tensor encodings).
      file_format: "array_record" (default, no TensorFlow needed) or "tfrecord" (needs TensorFlow).
      quantile_sketch_k: None (default): exact q01/q99, the training split's streams kept in memory; an
        integer k: one streaming pass through `quantiles.QuantileSketch` (k values per level; memory
        bounded, exact while a task has at most k frames), as `psr data import` does.
      manifest_extra: called after the last episode; its entries are added to the manifest (import report).
      displacement_horizons: prediction horizons p whose terminal-displacement stats are stored (key
        `displacement_p{p}`; default the paper's p = 30; skipped where episodes are too short for 2
        windows); a loader with a p not stored computes its own from the training split.
      delta_action_mask: bool[A_raw], the action channels learned relative to the joint state (openpi's
        delta actions; `delta_actions.py`); None: all False (absolute). Recorded in the manifest.
      action_space: "joint" (joint-position targets) or "tcp_delta" (tool-tip deltas); recorded.
      input_channel_masks: {task: {"ft" | "joint_state" | "joint_effort": bool[C]}}, the channels each
        task's windows mask as inputs (its channel config); recorded, nothing in the data changes.
      delta_action_horizons: action horizons k whose delta-action stats are stored (`actions_delta_k{k}`,
        every channel's, whatever the mask); a loader with another k computes its own.
    Returns:
      The dataset directory. Norm stats per task (training split) are in `out_dir/norm_stats/<task>/`.
    """
    import tensorflow_datasets as tfds

    out = pathlib.Path(out_dir).absolute()
    check_action_space(action_space, where="write_dataset: action_space")
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise ValueError(f"dataset name must be snake_case ([a-z][a-z0-9_]*), got {name!r}")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    if file_format == "tfrecord":
        _require_tensorflow("write tfrecord datasets")
    elif file_format != "array_record":
        raise ValueError(f"file_format must be 'array_record' or 'tfrecord', got {file_format!r}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        spool = tmp / "spool"
        spool.mkdir()
        sketches = None if quantile_sketch_k is None else TaskSketches(quantile_sketch_k)
        stream = _Stream(episodes, spec, heldout_fraction, heldout_seeds, spool, sketches)
        stream.displacement_horizons = tuple(displacement_horizons)
        stream.delta_action_horizons = tuple(delta_action_horizons)
        stream.store_root, stream.store_encoding = tmp / "store", "up-zlib" if image_encoding == "zlib" else "raw"
        builder = _builder_class(name)(stream=stream, image_encoding=image_encoding, data_dir=str(tmp / "tfds"), file_format=file_format)
        # tfds prints "Downloading and preparing ..." with the temporary path on stdout; progress is the
        # caller's to report (wrap the episode iterator in tqdm), so both are kept off the console.
        with contextlib.redirect_stdout(io.StringIO()), _tfds_progress_bar(False), _local_spill_files():
            builder.download_and_prepare(download_config=tfds.download.DownloadConfig(try_download_gcs=False))
        built = pathlib.Path(builder.data_dir)
        store_entry = stream.close_store()
        os.rename(tmp / "store" / STEP_STORE_DIR, built / STEP_STORE_DIR)
        stats_paths = {}
        sketched = {} if sketches is None else sketches.norm_stats()
        for task in sorted({**stream.train_values, **sketched}):
            if task in sketched:  # one streaming pass (displacement sketches included, see _Stream)
                stats = dict(sketched[task])
            else:
                stats = {key: compute_norm_stats(np.concatenate(v), key=f"{task}/{key}")
                         for key, v in stream.train_values[task].items()}
                for p in displacement_horizons:
                    if sum(max(len(x) - p, 0) for x in stream.train_states[task]) >= 2:  # else: absent, see above
                        stats[displacement_key(p)] = compute_displacement_stats(stream.train_states[task], p, task=task)
                pairs = list(zip(stream.train_values[task]["actions"], stream.train_states[task], strict=True))
                for k in delta_action_horizons:
                    stats[delta_key(k)] = compute_delta_stats(pairs, k, task=task)
            rel = pathlib.Path(NORM_STATS_DIR) / task
            save_norm_stats(built / rel, stats)
            stats_paths[task] = str(rel / "norm_stats.json")
        missing = sorted({e["task"] for e in stream.entries} - set(stats_paths))
        if missing:
            raise ValueError(f"tasks {missing} have no training episodes (all held out); norm stats need some")
        manifest = {
            "format": "psr-rlds", "version": FORMAT_VERSION, "name": name, "file_format": file_format,
            "image_encoding": image_encoding, "spec": _spec_json(stream.spec),
            "split_rule": {"heldout_fraction": heldout_fraction,
                           "heldout_seeds": None if heldout_seeds is None else sorted(int(s) for s in heldout_seeds)},
            "norm_stats": stats_paths, "episodes": stream.entries,
            "delta_action_mask": resolve_mask(delta_action_mask, stream.spec.action_dim, stream.spec.joint_dim,
                                              where="write_dataset: delta_action_mask").tolist(),
            "action_space": action_space, STEP_STORE_KEY: store_entry,
        }
        if input_channel_masks is not None:
            manifest["input_channel_masks"] = _input_masks_json(input_channel_masks, stream.spec)
        if manifest_extra is not None:
            manifest |= dict(manifest_extra())
        (built / MANIFEST).write_text(json.dumps(manifest, indent=2))
        if out.exists():  # overwrite: swap in, then delete the old one
            old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            os.rename(built, out)
            shutil.rmtree(old)
        else:
            os.rename(built, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


@contextlib.contextmanager
def _local_spill_files() -> Iterator[None]:
    """Lets tfds write splits over 1 GB without TensorFlow.

    tfds's writer keeps a split's serialized episodes in memory up to 1 GB and then spills them to
    temporary bucket files, which it opens through `tf.io.gfile` (TensorFlow). The buckets live in our
    local temporary directory, so without TensorFlow they are plain files here (same format: key,
    uint64 size, bytes); with TensorFlow installed nothing changes.
    """
    try:
        import tensorflow  # noqa: F401
    except ImportError:
        pass
    else:
        yield
        return
    import struct

    from tensorflow_datasets.core import shuffle

    class LocalBucket(shuffle._Bucket):
        def add(self, key: Any, data: bytes) -> None:
            if not self._fobj:
                os.makedirs(os.path.dirname(os.fspath(self._path)), exist_ok=True)
                self._fobj = open(os.fspath(self._path), "wb")  # noqa: SIM115  (closed by flush())
            self._fobj.write(shuffle._hkey_to_bytes(key) + struct.pack("=Q", len(data)))
            self._fobj.write(data)
            self._length += 1
            self._size += len(data)

        def read_values(self) -> Iterator[tuple[int, bytes]]:
            self.flush()
            if not os.path.exists(os.fspath(self._path)):
                return
            with open(os.fspath(self._path), "rb") as f:
                while buff := f.read(shuffle.HKEY_SIZE_BYTES):
                    (size,) = struct.unpack("=Q", f.read(8))
                    yield shuffle._read_hkey(buff), f.read(size)

        def del_file(self) -> None:
            if os.path.exists(os.fspath(self._path)):
                os.remove(os.fspath(self._path))

    before = shuffle._Bucket
    shuffle._Bucket = LocalBucket
    try:
        yield
    finally:
        shuffle._Bucket = before


@contextlib.contextmanager
def _tfds_progress_bar(enable: bool) -> Iterator[None]:
    import tensorflow_datasets as tfds
    from tensorflow_datasets.core.utils import tqdm_utils

    before = tqdm_utils._active  # tfds keeps this switch module-global; restore it afterwards
    tfds.display_progress_bar(enable)
    try:
        yield
    finally:
        tfds.display_progress_bar(before)


# ---------------------------------------------------------------------------------------------- reading


def _require_tensorflow(what: str) -> None:
    try:
        import tensorflow  # noqa: F401
    except ImportError:
        raise DatasetError(
            f"TensorFlow is needed to {what} (tfrecord RLDS datasets such as Open-X); install the `tf` extra: "
            "pip install 'psr-jax[tf]'. Datasets written by psr-jax (array_record) need no TensorFlow."
        ) from None


def _decode_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def episode_from_record(record: Mapping[str, Any], *, name: str, spec: EpisodeSpec | None = None) -> Episode:
    """An Episode from one decoded tfds record (`steps` a per-step indexable source, or stacked arrays)."""
    steps = record["steps"]
    if isinstance(steps, Mapping):  # already stacked along time
        stacked = steps
    else:
        # A tfds data source is indexed step by step (slicing it breaks); tf.data steps only iterate.
        rows = [steps[j] for j in range(len(steps))] if hasattr(steps, "__getitem__") else list(steps)
        if not rows:
            raise EpisodeError(name, "steps", "episode has no steps")
        stacked = _stack_rows(rows)
    if spec is not None:  # streams of 0 channels are not stored (see `_features`)
        empty = {k: c for k, c in (("ft", spec.ft_channels), ("joint_state", spec.joint_dim),
                                   ("joint_effort", spec.effort_channels)) if c == 0}
        if empty:
            n = len(np.asarray(stacked["action"]))
            stacked = {**stacked, "observation": {**stacked["observation"],
                                                  **{k: np.zeros((n, 0), np.float32) for k in empty if k not in stacked["observation"]}}}
    d = {"steps": stacked, "episode_metadata": dict(record["episode_metadata"])}
    return Episode.from_dict(d, name=name, spec=spec)


def _stack_rows(rows: list[Mapping[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in rows[0].items():
        out[k] = _stack_rows([r[k] for r in rows]) if isinstance(v, Mapping) else np.stack([np.asarray(r[k]) for r in rows])
    return out


def open_dataset(path: str | os.PathLike, splits: Collection[str], *, error: type[Exception] = DatasetError,
                 flag: str = "--data") -> RLDSDataset:
    """The dataset a program's `flag` names, each of `splits` holding episodes. Every problem is one `error`
    naming the flag and the path: no such directory, not a readable dataset (whatever tfds raised, on one
    line), or an empty split (for the held-out split, with the command that writes one)."""
    p = pathlib.Path(path).expanduser()
    if not p.is_dir():
        raise error(f"{flag} {path}: no such directory")
    try:
        ds = RLDSDataset(p)
    except Exception as e:  # tfds and array_record raise their own types for a damaged dataset
        raise error(f"{flag} {path}: not a readable dataset ({' '.join(str(e).split())[:400]})") from None
    for split in splits:
        if split in ds.splits and ds.entries(split):
            continue
        how = ""
        if split == HELDOUT:  # an import records its report in the manifest: name the command that wrote it
            how = ("; write it with " + ("psr data import --heldout-fraction > 0 (and enough episodes per task to "
                                         "hold one out)" if "import" in ds.manifest else
                                         "psr sim generate --heldout-fraction > 0"))
        raise error(f"{flag} {path}: has no {split!r} episodes (splits: {list(ds.splits)}){how}")
    return ds


class RLDSDataset:
    """Random access to a dataset written by `write_dataset` (array_record; no TensorFlow).

    `len(ds.split(s))` episodes per split; `ds.record(s, i)` is the raw tfds record (its `steps` decode
    lazily, one step per index), `ds.episode(s, i)` the decoded, validated `Episode`; `ds.entries(s)` the
    manifest rows (task, seed, success, num_steps); `ds.norm_stats(task)` the task's openpi stats.
    """

    def __init__(self, path: str | os.PathLike):
        import tensorflow_datasets as tfds

        self.path = pathlib.Path(path).absolute()
        manifest_file = self.path / MANIFEST
        if not manifest_file.is_file():
            if (self.path / "dataset_info.json").is_file():
                raise DatasetError(f"{self.path} is a tfds dataset without a psr-jax manifest ({MANIFEST}); read it with read_dataset()")
            raise DatasetError(f"{self.path}: not a dataset directory (no {MANIFEST})")
        try:
            self.manifest = json.loads(manifest_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{manifest_file}: not valid JSON ({e})") from e
        if not isinstance(self.manifest, dict) or self.manifest.get("format") != "psr-rlds" \
                or self.manifest.get("version") != FORMAT_VERSION:
            got = self.manifest if isinstance(self.manifest, dict) else {}
            raise DatasetError(f"{manifest_file}: unsupported format {got.get('format')!r} "
                               f"version {got.get('version')!r} (expected 'psr-rlds' {FORMAT_VERSION})")
        try:
            s = self.manifest["spec"]
            self.spec = EpisodeSpec(cameras=tuple(s["cameras"]), ft_channels=s["ft_channels"], joint_dim=s["joint_dim"],
                                    effort_channels=s["effort_channels"], action_dim=s["action_dim"],
                                    image_size=tuple(s["image_size"]))
        except (KeyError, TypeError) as e:
            raise DatasetError(f"{manifest_file}: manifest spec lacks {e} (not written by write_dataset?)") from e
        missing = [k for k in ("file_format", "episodes") if k not in self.manifest]
        if missing:
            raise DatasetError(f"{manifest_file}: manifest lacks {missing} (not written by write_dataset?)")
        if self.manifest["file_format"] != "array_record":
            raise DatasetError(f"{self.path} is stored as {self.manifest['file_format']}, which has no random access; "
                               "read it with read_dataset() (needs TensorFlow) or rewrite it as array_record")
        self._builder = tfds.builder_from_directory(self.path)
        self._sources: dict[str, Any] = {}
        self._entries: dict[str, list[dict[str, Any]]] = {}
        self.step_store: StepStore | None = None
        if self.manifest.get(STEP_STORE_KEY):
            try:
                self.step_store = StepStore(self.path, self.manifest[STEP_STORE_KEY], self.spec,
                                            {s: [e["num_steps"] for e in self.entries(s)] for s in SPLITS})
            except ValueError as e:
                raise DatasetError(f"{manifest_file}: {e}") from e
        else:
            warnings.warn(f"{self.path} has no per-step store: every window reads its whole episode (slow, memory "
                          f"grows with episode size); add the store with `psr data migrate {self.path}`", stacklevel=2)

    @property
    def splits(self) -> tuple[str, ...]:
        return tuple(s for s in SPLITS if any(e["split"] == s for e in self.manifest["episodes"]))

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(sorted({e["task"] for e in self.manifest["episodes"]}))

    def entries(self, split: str) -> list[dict[str, Any]]:
        """The manifest rows of a split, in index order (task, seed, success, num_steps, name)."""
        self._check_split(split)
        if split not in self._entries:
            self._entries[split] = [e for e in self.manifest["episodes"] if e["split"] == split]
        return self._entries[split]

    def _check_split(self, split: str) -> None:
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; expected one of {list(SPLITS)}")

    def source(self, split: str) -> Any:
        """The tfds random-access data source of a split (thread-safe reads)."""
        self._check_split(split)
        if split not in self._sources:
            if split not in self._builder.info.splits:
                self._sources[split] = []
            else:
                self._sources[split] = self._builder.as_data_source(split=split)
        return self._sources[split]

    def record(self, split: str, index: int) -> Mapping[str, Any]:
        return self.source(split)[index]

    def episode(self, split: str, index: int) -> Episode:
        e = self.entries(split)[index]
        name = f"{split}[{index}] ({e['task']}, seed {e['seed']})"
        return episode_from_record(self.record(split, index), name=name, spec=self.spec)

    def episodes(self, split: str | None = None) -> Iterator[Episode]:
        for s in (split,) if split else self.splits:
            for i in range(len(self.entries(s))):
                yield self.episode(s, i)

    @property
    def delta_action_mask(self) -> np.ndarray:
        """bool[A_raw]: the action channels learned relative to the joint state (absent: all False)."""
        try:
            return resolve_mask(self.manifest.get("delta_action_mask"), self.spec.action_dim, self.spec.joint_dim)
        except ValueError as e:
            raise DatasetError(f"{self.path / MANIFEST}: {e}") from None

    @property
    def action_space(self) -> str:
        """"joint" | "tcp_delta" (absent: "joint")."""
        try:
            return check_action_space(self.manifest.get("action_space", DEFAULT_ACTION_SPACE))
        except ValueError as e:
            raise DatasetError(f"{self.path / MANIFEST}: {e}") from None

    def input_channel_masks(self, task: str) -> dict[str, np.ndarray] | None:
        """The task's channel config {ft, joint_state, joint_effort: bool[C]} (None: every channel)."""
        masks = self.manifest.get("input_channel_masks", {}).get(task)
        return None if masks is None else {f: np.asarray(m, bool) for f, m in masks.items()}
    def sensor_episode(self, split: str, index: int) -> Episode:
        """Episode `index` of `split` without images (`images` empty): from the per-step store, reading no
        image; a dataset without the store decodes the whole episode and drops its images."""
        e = self.entries(split)[index]
        name = f"{split}[{index}] ({e['task']}, seed {e['seed']})"
        if self.step_store is None:
            return dataclasses.replace(self.episode(split, index), images={})
        return sensor_episode(self.step_store.sensors(split, index), e, name=name, spec=self.spec)

    def sensor_episodes(self, split: str | None = None) -> Iterator[Episode]:
        for s in (split,) if split else self.splits:
            for i in range(len(self.entries(s))):
                yield self.sensor_episode(s, i)

    def frames(self, split: str, index: int, t: int) -> dict[str, np.ndarray]:
        """The camera frames of step t of episode `index` ({camera: uint8[H, W, 3]}): one store record
        (without the store: the step of the whole decoded record)."""
        if self.step_store is not None:
            return self.step_store.frames(split, index, t)
        obs = self.record(split, index)["steps"][t]["observation"]  # one step at a time: slicing steps breaks
        return {c: np.asarray(obs[c]) for c in self.spec.cameras}

    def norm_stats(self, task: str) -> dict[str, NormStats]:
        rel = self.manifest["norm_stats"].get(task)
        if rel is None:
            raise DatasetError(f"{self.path}: no norm stats for task {task!r}; tasks with stats: {sorted(self.manifest['norm_stats'])}")
        return load_norm_stats(self.path / rel)


def migrate_dataset(path: str | os.PathLike) -> dict[str, Any]:
    """Adds the per-step store to a dataset written without it (`psr data migrate DIR`); returns its
    manifest entry. Reads every episode once, one at a time; atomic (`step_store.migrate`)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the "no per-step store" warning: that is what this fixes
        ds = RLDSDataset(path)
    episodes = ((s, ds.episode(s, i)) for s in ds.splits for i in range(len(ds.entries(s))))
    return migrate_step_store(ds.path, episodes, ds.manifest, ds.path / MANIFEST)


def read_dataset(path: str | os.PathLike, split: str | None = None, *,
                 rename: Mapping[str, str] | None = None) -> Iterator[Episode]:
    """Episodes of a dataset directory: one written by `write_dataset`, or any RLDS tfds builder directory.

    tfrecord datasets (ours written with file_format="tfrecord", or foreign ones such as Open-X and
    DROID) are read through tf.data and need TensorFlow (the `tf` extra). Their steps must carry the keys
    of `episode.py`; `rename` maps our observation keys to a foreign dataset's (e.g.
    {"base_0_rgb": "image", "joint_state": "state"}); a key still missing is an error naming it.
    """
    p = pathlib.Path(path)
    manifest = json.loads((p / MANIFEST).read_text()) if (p / MANIFEST).is_file() else None
    if manifest is not None and manifest.get("file_format") == "array_record" and not rename:
        yield from RLDSDataset(p).episodes(split)
        return
    info = p / "dataset_info.json"
    if not info.is_file():
        raise DatasetError(f"{p}: not a dataset directory (neither {MANIFEST} nor dataset_info.json)")
    fmt = json.loads(info.read_text()).get("fileFormat", "tfrecord")
    if fmt != "array_record":
        _require_tensorflow("read tfrecord datasets")
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(p)
    splits = (split,) if split else tuple(s for s in SPLITS if s in builder.info.splits) or tuple(builder.info.splits)
    for s in splits:
        if fmt == "array_record":
            src = builder.as_data_source(split=s)
            records: Iterable[Any] = (src[i] for i in range(len(src)))
        else:
            records = tfds.as_numpy(builder.as_dataset(split=s, shuffle_files=False))
        for i, rec in enumerate(records):
            yield episode_from_record(_renamed(rec, rename), name=f"{s}[{i}]")


def _renamed(record: Mapping[str, Any], rename: Mapping[str, str] | None) -> Mapping[str, Any]:
    if not rename:
        return record
    steps = record["steps"]
    rows = [steps[j] for j in range(len(steps))] if hasattr(steps, "__getitem__") else list(steps)
    renamed = []
    for row in rows:
        obs = row["observation"]
        out = {k: v for k, v in obs.items() if k not in set(rename.values())}
        out |= {ours: obs[theirs] for ours, theirs in rename.items() if theirs in obs}  # all at once: swaps work
        renamed.append({**row, "observation": out})
    return {**record, "steps": renamed}
