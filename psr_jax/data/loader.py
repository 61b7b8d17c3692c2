"""Batches of training windows: deterministic by (seed, epoch), sharded, prefetched, exactly resumable.

The window index of a split lists every (episode, t) pair, episode by episode (`windowing.window_starts`).
Epoch e visits it in the order `default_rng((seed, e)).permutation(N)`; global batch b of that epoch is
positions [b B, (b + 1) B) of the order (the last partial batch is dropped, so shapes stay static). Each
host builds only its rows of every global batch, rows [i B / P, (i + 1) B / P) for process i of P, and,
given a mesh, places them as one global `jax.Array` sharded over the mesh's data axes
(`jax.make_array_from_process_local_data`). Batch (e, b) is therefore a pure function of the seed and
the dataset: the iterator state is just {epoch, batch} (plus what checks it belongs to this run), and a
restored loader yields the very same batches as one that never stopped.

A background thread builds the next `prefetch` batches (windows in a small thread pool; numpy's resize
and zlib release the GIL) while the training step runs; `state()` always describes the next batch the
*consumer* will get, not what the thread has prepared.

Per-example keys are `schema.py`'s; a batch adds a leading axis B / P (numpy) or B (a sharded
jax.Array). Letters: B global batch, P process count.

Why not grain: grain's `MapDataset` shuffles and checkpoints well, but it would add a second notion of
position (its iterator state) next to the (epoch, batch) we need for multi-host row slicing and mesh
placement; building the ~40 lines of ordering here keeps both exact and testable.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from psr_jax.data.delta_actions import is_delta
from psr_jax.data.episode import Episode
from psr_jax.data.normalization import TaskNormalizer
from psr_jax.data.rlds import TRAIN, RLDSDataset
from psr_jax.data.windowing import (
    EpisodeStreams,
    Window,
    WindowConfig,
    image_window,
    prepare_episode,
    sensor_window,
    tokenize,
    window_starts,
)


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    batch_size: int  # B: the global batch, over all hosts
    seed: int = 0  # shuffling seed; epoch e uses default_rng((seed, e))
    split: str = TRAIN
    shuffle: bool = True
    with_images: bool = True  # False: sensor/action keys only (Stage-1 ablations, benchmarks)
    prefetch: int = 2  # batches prepared ahead by the background thread (0: build on the caller's thread)
    num_workers: int = 2  # threads building the windows of one batch
    num_epochs: int | None = None  # None: iterate forever
    record_cache: int = 16  # datasets without the per-step store: decoded episode records kept for image reads (LRU)

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"LoaderConfig.batch_size must be >= 1, got {self.batch_size}")
        if self.prefetch < 0 or self.num_workers < 1 or self.record_cache < 1:
            raise ValueError(f"LoaderConfig: need prefetch >= 0, num_workers >= 1, record_cache >= 1; got {self}")


def stack_windows(windows: Sequence[Window]) -> dict[str, Any]:
    """Stacks per-example windows (nested dicts of arrays) along a new leading batch axis."""
    first = windows[0]
    return {k: stack_windows([w[k] for w in windows]) if isinstance(v, Mapping) else np.stack([w[k] for w in windows])
            for k, v in first.items()}


class WindowLoader:
    """Iterator over batches of windows of one split of an `RLDSDataset` (see the module docstring)."""

    def __init__(
        self,
        dataset: RLDSDataset,
        window_config: WindowConfig,
        config: LoaderConfig,
        *,
        normalizer: TaskNormalizer | None = None,
        tokenizer: Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
        mesh: Any = None,
        data_axes: str | tuple[str, ...] = ("batch", "fsdp"),
        process_index: int | None = None,
        process_count: int | None = None,
        input_masks: Mapping[str, Mapping[str, Any] | None] | None = None,
    ):
        """`input_masks`: {task: {ft | joint_state | joint_effort: bool[C]}}, the inputs each task's windows
        mask (its channel config, e.g. `dataset.input_channel_masks(task)`); None: every real channel."""
        import jax

        self.dataset, self.window_config, self.config = dataset, window_config, config
        self.normalizer = normalizer or TaskNormalizer({t: dataset.norm_stats(t) for t in dataset.tasks})
        p = window_config.prediction_horizon
        if not all(self.normalizer.has_displacement_stats(t, p) for t in dataset.tasks if t in self.normalizer.stats):
            # The dataset stores displacement stats for its own horizons; other p: from the TRAIN split
            # (whichever split this loader reads), as the stored ones were.
            self.normalizer = self.normalizer.with_displacement_stats(dataset.sensor_episodes(TRAIN), p)
        k = window_config.action_horizon
        if is_delta(window_config.delta_action_mask) and not all(
                self.normalizer.has_delta_stats(t, k) for t in dataset.tasks if t in self.normalizer.stats):
            # delta-action stats for this k: from the TRAIN split too (delta_actions.py)
            self.normalizer = self.normalizer.with_delta_stats(dataset.sensor_episodes(TRAIN), k)
        self.input_masks = dict(input_masks or {})
        self._tokenizer = tokenizer
        # cameras the model takes but the dataset lacks (an import without a wrist camera): masked in every window
        self._absent_cameras = frozenset(window_config.cameras) - frozenset(dataset.spec.cameras)
        self.process_index = jax.process_index() if process_index is None else process_index
        self.process_count = jax.process_count() if process_count is None else process_count
        if config.batch_size % self.process_count:
            raise ValueError(f"batch_size {config.batch_size} is not divisible by the process count {self.process_count}")
        self.local_batch_size = config.batch_size // self.process_count
        self._sharding = None
        if mesh is not None:
            axes = (data_axes,) if isinstance(data_axes, str) else tuple(a for a in data_axes if a in mesh.axis_names)
            self._sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axes))

        # Every episode is read (sensors only: the per-step store reads no image), validated and normalized
        # once, here: bad input fails before training.
        self._streams: list[EpisodeStreams] = []
        index = []
        for i in range(len(dataset.entries(config.split))):
            ep: Episode = dataset.sensor_episode(config.split, i)
            self._streams.append(prepare_episode(ep, self.normalizer, window_config, self.input_masks.get(ep.task)))
            index.extend((i, int(t)) for t in window_starts(ep.num_steps, window_config))
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)  # (episode, t) per window
        self.batches_per_epoch = len(self.index) // config.batch_size
        if self.batches_per_epoch == 0:
            raise ValueError(f"split {config.split!r} has {len(self.index)} windows, fewer than one batch of {config.batch_size}")

        self._records: collections.OrderedDict[int, Any] = collections.OrderedDict()
        self._records_lock = threading.Lock()  # guards the record cache and the cached epoch order
        self._order: tuple[int, np.ndarray | None] = (-1, None)
        self._pool = concurrent.futures.ThreadPoolExecutor(config.num_workers, thread_name_prefix="psr-windows")
        self._epoch, self._batch = 0, 0  # the next batch the consumer gets
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ ordering (pure functions)

    @property
    def num_windows(self) -> int:
        return int(self.index.shape[0])

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The order in which epoch `epoch` visits the window index (a permutation of N)."""
        with self._records_lock:
            if self._order[0] == epoch:
                return self._order[1]
        if self.config.shuffle:
            order = np.random.default_rng((self.config.seed, epoch)).permutation(self.num_windows)
        else:
            order = np.arange(self.num_windows)
        with self._records_lock:
            self._order = (epoch, order)
        return order

    def batch_indices(self, epoch: int, batch: int) -> np.ndarray:
        """Window-index rows of this host for global batch `batch` of `epoch`: int64[B / P]."""
        order = self.epoch_order(epoch)
        rows = order[batch * self.config.batch_size:(batch + 1) * self.config.batch_size]
        lo = self.process_index * self.local_batch_size
        return rows[lo:lo + self.local_batch_size]

    # ------------------------------------------------------------------ building

    def _record(self, episode: int) -> Any:
        with self._records_lock:
            if episode in self._records:
                self._records.move_to_end(episode)
                return self._records[episode]
        rec = self.dataset.record(self.config.split, episode)
        with self._records_lock:
            self._records[episode] = rec
            while len(self._records) > self.config.record_cache:
                self._records.popitem(last=False)
        return rec

    def window(self, row: int) -> Window:
        """The window at row `row` of the index."""
        e, t = (int(v) for v in self.index[row])
        streams = self._streams[e]
        win = sensor_window(streams, t, self.window_config)
        if self.config.with_images:
            if self.dataset.step_store is not None:  # one record: step t's frames, no other step's
                frames = self.dataset.frames(self.config.split, e, t)
            else:  # a dataset without the store (warned when opened): the step of the cached whole record
                frames = self._record(e)["steps"][t]["observation"]  # one step at a time: slicing steps breaks
            win |= image_window(frames, self.window_config, self._absent_cameras)
        if self._tokenizer is not None:
            win |= tokenize(streams, win["state"], self._tokenizer)
        return win

    def build_batch(self, epoch: int, batch: int) -> dict[str, Any]:
        rows = self.batch_indices(epoch, batch)
        windows = list(self._pool.map(self.window, rows))
        out = stack_windows(windows)
        if self._sharding is not None:
            import jax

            out = jax.tree.map(lambda x: jax.make_array_from_process_local_data(self._sharding, x), out)
        return out

    # ------------------------------------------------------------------ iteration and state

    def _positions(self, epoch: int, batch: int) -> Iterator[tuple[int, int]]:
        while self.config.num_epochs is None or epoch < self.config.num_epochs:
            yield epoch, batch
            batch += 1
            if batch == self.batches_per_epoch:
                epoch, batch = epoch + 1, 0

    @staticmethod
    def _put(q: queue.Queue, item: Any, stop: threading.Event) -> bool:
        """Blocks until `item` is queued (True) or the loader is being halted (False)."""
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _produce(self, q: queue.Queue, stop: threading.Event, epoch: int, batch: int) -> None:
        try:
            for pos in self._positions(epoch, batch):
                if not self._put(q, (pos, self.build_batch(*pos)), stop):
                    return
            self._put(q, None, stop)
        except BaseException as e:  # handed to the consumer, which re-raises it
            self._put(q, e, stop)

    def _start(self) -> None:
        self._stop = threading.Event()
        self._queue = queue.Queue(maxsize=self.config.prefetch)
        self._thread = threading.Thread(target=self._produce, args=(self._queue, self._stop, self._epoch, self._batch),
                                        name="psr-prefetch", daemon=True)
        self._thread.start()

    def _halt(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
        self._thread, self._queue = None, None

    def __iter__(self) -> WindowLoader:
        return self

    def __next__(self) -> dict[str, Any]:
        if self.config.num_epochs is not None and self._epoch >= self.config.num_epochs:
            raise StopIteration
        if self.config.prefetch == 0:
            out = self.build_batch(self._epoch, self._batch)
        else:
            if self._thread is None:
                self._start()
            item = self._queue.get()
            if item is None:
                self._halt()
                raise StopIteration
            if isinstance(item, BaseException):
                self._halt()
                raise item
            (epoch, batch), out = item
            assert (epoch, batch) == (self._epoch, self._batch), "prefetch thread out of step"
        self._batch += 1
        if self._batch == self.batches_per_epoch:
            self._epoch, self._batch = self._epoch + 1, 0
        return out

    def state(self) -> dict[str, int]:
        """The position of the next *global* batch, plus what `restore` checks; JSON-serializable (orbax
        JsonSave). It holds nothing of the process count: each process derives its rows of batch (e, b)
        from the global order, so a run saved by P processes resumes on any P' that divides the batch."""
        return {"epoch": self._epoch, "batch": self._batch, "seed": self.config.seed, "batch_size": self.config.batch_size,
                "num_windows": self.num_windows}

    def restore(self, state: Mapping[str, int]) -> None:
        """Continues from `state` (from `state()`): the next batch is the one that followed it originally.
        A `process_count` in the state (written by older runs) is ignored, for the reason in `state`."""
        mine = self.state()
        for key in ("seed", "batch_size", "num_windows"):
            if int(state[key]) != mine[key]:
                raise ValueError(f"loader state does not fit this loader: {key} is {state[key]} in the state, {mine[key]} here")
        if not 0 <= int(state["batch"]) < self.batches_per_epoch:
            raise ValueError(f"loader state batch {state['batch']} outside [0, {self.batches_per_epoch})")
        self._halt()
        self._epoch, self._batch = int(state["epoch"]), int(state["batch"])

    def close(self) -> None:
        self._halt()
        self._pool.shutdown(wait=True)

    def __enter__(self) -> WindowLoader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
