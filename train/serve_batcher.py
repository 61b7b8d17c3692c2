"""Dynamic batching for `psr serve`: one inference thread runs every model call, off the event loop.

Connections hand prepared requests (`PSRPolicy.prepare` results: a batch-of-1 model input and its noise
key) to `Batcher.submit` and await the future it returns. The thread looks at the n requests waiting (it
never waits for more, so a lone request is not delayed), takes the oldest s of them, pads the group to a
compiled batch size by repeating its last request, runs ONE `PSRPolicy.sample_batch` call and resolves
each future with its row, float32[k, A] (normalized). The compiled sizes are `batch_sizes(max_batch)`:
powers of two below `max_batch`, and `max_batch`; `warm_up` compiles, runs and times each before the
server accepts a connection, so no request pays a compile.

How many to take (`plan`): with `batching="measured"` (the default) the group that starts the fastest
way to serve all n waiting requests, by the call times measured at warm-up and then kept up to date by
every call (a moving average, so a wrong estimate, e.g. from a load spike at start-up, corrects itself
after a few calls); with `"greedy"`, all of them (up to `max_batch`). The two differ where a batched
call costs more than separate ones. On a CPU that was the case until the prefix pass was chunked per
example (`Pi05.cpu_sample_chunk_bytes`: XLA gave a batch's large attention and SigLIP temporaries fresh,
page-faulting memory on every call, so a batch of 16 cost twice what 16 single calls cost); now a batch
costs about what its requests cost alone there, and "measured" batches where the timings say it pays.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Literal

import jax
import numpy as np
from psr_train.policy import PSRPolicy

COST_UPDATE = 0.3  # weight of the newest call in a batch size's moving-average call time


def batch_sizes(max_batch: int) -> tuple[int, ...]:
    """The batch sizes compiled for `max_batch`: 1, 2, 4, ... below it, and `max_batch` itself."""
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    sizes, b = [], 1
    while b < max_batch:
        sizes.append(b)
        b *= 2
    return (*sizes, max_batch)


def plan(waiting: int, cost_ms: Mapping[int, float]) -> int:
    """How many of `waiting` requests the next call takes: the first group of the cheapest way to serve
    them all with calls of the compiled sizes (keys of `cost_ms`, a padded call costs its size's time)."""
    if waiting < 1:
        raise ValueError(f"plan: need at least one waiting request, got {waiting}")
    sizes = sorted(cost_ms)
    best, first = [0.0] * (waiting + 1), [0] * (waiting + 1)
    for n in range(1, waiting + 1):
        options = [(cost_ms[s] + best[max(n - s, 0)], -s) for s in sizes]  # a tie: the larger group
        best[n], neg_size = min(options)
        first[n] = min(-neg_size, n)
    return first[waiting]


@dataclasses.dataclass
class _Item:
    batch: Mapping[str, Any]
    key: jax.Array
    future: concurrent.futures.Future
    queued: float  # time.perf_counter() at submit


@dataclasses.dataclass
class BatchStats:
    """What the thread has done (read by the server's log and tests)."""

    calls: int = 0
    requests: int = 0
    largest: int = 0  # most requests in one call


class Batcher:
    """The inference thread. `policy` owns the parameters and compiled programs (its forks share them)."""

    def __init__(self, policy: PSRPolicy, max_batch: int, batching: Literal["measured", "greedy"] = "measured"):
        if batching not in ("measured", "greedy"):
            raise ValueError(f"batching must be 'measured' or 'greedy', got {batching!r}")
        self.policy, self.max_batch, self.batching = policy, max_batch, batching
        self.sizes = batch_sizes(max_batch)
        self.cost_ms: dict[int, float] = {}  # measured call time per compiled size (warm_up)
        self.stats = BatchStats()
        self._waiting: collections.deque[_Item] = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="psr-serve-inference", daemon=True)

    def warm_up(self, batch: Mapping[str, Any], key: jax.Array, log: Callable[[str], None] = print,
                rounds: int = 3) -> None:
        """Compiles every batch size on one prepared request, then times them (before `start`): `rounds`
        rounds of one call per size, interleaved so that load changes hit every size alike, keeping each
        size's fastest call (a load spike only ever slows a call down)."""
        for size in self.sizes:
            t0 = time.perf_counter()
            self.policy.sample_batch([batch] * size, [key] * size)
            log(f"    batch size {size}: compiled and run in {time.perf_counter() - t0:.1f} s")
        times: dict[int, list[float]] = {size: [] for size in self.sizes}
        for _ in range(rounds):
            for size in self.sizes:
                t0 = time.perf_counter()
                self.policy.sample_batch([batch] * size, [key] * size)
                times[size].append((time.perf_counter() - t0) * 1e3)
        self.cost_ms = {size: min(ts) for size, ts in times.items()}
        log("    call time per batch size (fastest of " + f"{rounds}): " + ", ".join(
            f"{size}: {ms:.0f} ms ({ms / size:.0f} ms a request)" for size, ms in self.cost_ms.items()))

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout=60)

    def submit(self, batch: Mapping[str, Any], key: jax.Array) -> concurrent.futures.Future:
        """Queues one prepared request; the future resolves to (normalized chunk float32[k, A], timing dict)."""
        future: concurrent.futures.Future = concurrent.futures.Future()
        with self._cond:
            if self._closing:
                raise RuntimeError("the inference thread is shutting down")
            self._waiting.append(_Item(batch, key, future, time.perf_counter()))
            self._cond.notify()
        return future

    def _take(self) -> list[_Item] | None:
        with self._cond:
            while not self._waiting and not self._closing:
                self._cond.wait()
            if not self._waiting:
                return None
            n = min(len(self._waiting), self.max_batch)
            if self.batching == "measured" and self.cost_ms:
                n = plan(n, self.cost_ms)
            return [self._waiting.popleft() for _ in range(n)]

    def _run(self) -> None:
        while (items := self._take()) is not None:
            size = next(s for s in self.sizes if s >= len(items))
            padded = items + [items[-1]] * (size - len(items))
            t0 = time.perf_counter()
            try:
                chunks = self.policy.sample_batch([i.batch for i in padded], [i.key for i in padded])
            except Exception as e:  # an unexpected model failure: every waiting request gets it
                for item in items:
                    item.future.set_exception(e)
                continue
            model_ms = (time.perf_counter() - t0) * 1e3
            if size in self.cost_ms:
                self.cost_ms[size] += COST_UPDATE * (model_ms - self.cost_ms[size])
            self.stats.calls += 1
            self.stats.requests += len(items)
            self.stats.largest = max(self.stats.largest, len(items))
            for row, item in enumerate(items):
                timing = {"queue_ms": (t0 - item.queued) * 1e3, "model_ms": model_ms, "batch_size": len(items)}
                item.future.set_result((np.asarray(chunks[row]), timing))
