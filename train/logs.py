"""What a training run shows: a progress bar, compile announcements, metrics.jsonl, TensorBoard, a memory plan.

    RUN_DIR/metrics.jsonl    one JSON object per logged step: step, loss, grad_norm, learning_rate,
                             steps_per_s, the loss's metrics (e.g. mse/ft), and per MoE layer
                             moe/<layer>/<stream>/expert_load (a list) and .../dropped_fraction; held-out
                             evaluations are rows with `eval/` keys
    RUN_DIR/tb/              TensorBoard event files of the same scalars (tensorboardX)

Only process 0 writes (every process computes the same replicated metrics). On resume the rows after the
restored step are dropped first, so the file reads as if the run had never stopped.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import numpy as np
from psr_train.run_files import METRICS, TENSORBOARD


def say(text: str) -> None:
    """A status line on stderr (the progress bar's stream), flushed."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


@contextlib.contextmanager
def announce(what: str, log: Callable[[str], None] = say) -> Iterator[None]:
    """`compiling the Stage-2 step ...` before, `... done in 12.3 s` after: no long silence."""
    log(f"{what} ...")
    t0 = time.perf_counter()
    yield
    log(f"{what}: done in {time.perf_counter() - t0:.1f} s")


def _jsonable(v: Any) -> Any:
    if v is None:
        return None
    a = np.asarray(v)
    if a.ndim == 0:
        x = a.item()
        return x if not isinstance(x, float) or math.isfinite(x) else str(x)
    return a.tolist()


def strict_json(v: Any) -> Any:
    """`v` with every non-finite float replaced by None (JSON null): metrics.jsonl is strict JSON
    (`json.dumps(..., allow_nan=False)`; a bare NaN would break strict readers)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {k: strict_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [strict_json(x) for x in v]
    if isinstance(v, np.generic | np.ndarray):
        return strict_json(np.asarray(v).tolist())
    return v


def metrics_row(step: int, metrics: Mapping[str, Any], **extra: float) -> dict[str, Any]:
    """A JSON row: scalars as numbers, per-expert vectors as lists (router diagnostics other than the
    expert loads and dropped fractions are left out to keep rows short)."""
    row: dict[str, Any] = {"step": int(step)}
    for k, v in metrics.items():
        is_router = k.startswith("moe/") or "/moe/" in k  # PSR-VLA's encoder MoE, forcevla/moe/, forcevla2/moe/
        if is_router and not (k.endswith("/expert_load") or k.endswith("/dropped_fraction")):
            continue
        row[k] = _jsonable(v)
    row.update(extra)
    return row


class MetricsLog:
    """metrics.jsonl + TensorBoard of one run (a no-op on processes other than 0)."""

    def __init__(self, run_dir: str | os.PathLike, *, resume_step: int | None, enabled: bool = True):
        self.enabled = enabled
        self.path = pathlib.Path(run_dir) / METRICS
        self._tb = None
        if not enabled:
            return
        if resume_step is None:
            self.path.write_text("")
        elif self.path.exists():  # keep the rows up to the restored step (and its evaluation)
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            self.path.write_text("".join(line + "\n" for line in kept))
        try:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(pathlib.Path(run_dir) / TENSORBOARD))
        except ImportError:
            say("tensorboardX is not installed: no TensorBoard events (pip install tensorboardX)")
        self._file = self.path.open("a")

    def write(self, row: Mapping[str, Any]) -> None:
        if not self.enabled:
            return
        row = strict_json(dict(row))
        self._file.write(json.dumps(row, allow_nan=False) + "\n")
        self._file.flush()
        if self._tb is not None:
            step = int(row["step"])
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self._tb.add_scalar(k, v, step)
                elif isinstance(v, list) and v and all(isinstance(x, (int, float)) for x in v):
                    for i, x in enumerate(v):  # a per-expert vector (expert loads): one scalar per expert
                        self._tb.add_scalar(f"{k}/{i}", x, step)

    def close(self) -> None:
        if not self.enabled:
            return
        self._file.close()
        if self._tb is not None:
            self._tb.close()


class Progress:
    """A tqdm bar: step, loss, lr, steps/s and ETA (tqdm's own rate and remaining time)."""

    def __init__(self, total: int, initial: int, desc: str, enabled: bool = True):
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, desc=desc, unit="step", file=sys.stderr,
                        disable=not enabled, dynamic_ncols=True, mininterval=0.5)

    def update(self, step: int, loss: float, lr: float, steps_per_s: float) -> None:
        self.bar.set_postfix_str(f"loss {loss:.4f} lr {lr:.2e} {steps_per_s:.2f} steps/s", refresh=False)
        self.bar.update(step - self.bar.n)

    def write(self, text: str) -> None:
        self.bar.write(text, file=sys.stderr)

    def close(self) -> None:
        self.bar.close()


def _gib(n: float) -> str:
    return f"{n / 2**30:.3f} GiB" if n >= 2**24 else f"{n / 2**20:.2f} MiB"


def memory_plan(compiled: Any, parts: Mapping[str, Mapping[str, int]]) -> str:
    """Bytes per device of the parameters / optimizer state (`parts`: {name: {device: bytes}}) and the
    compiled step's arguments, outputs and temporaries (`memory_analysis()`)."""
    lines = ["memory plan (bytes per device):"]
    for name, per_device in parts.items():
        vals = list(per_device.values()) or [0]
        lines.append(f"  {name:<22}{_gib(max(vals)):>14}  (max over {len(vals)} local devices)")
    try:
        m = compiled.memory_analysis()
    except Exception:  # some backends do not implement it
        m = None
    if m is not None:
        for label, attr in (("step arguments", "argument_size_in_bytes"), ("step outputs", "output_size_in_bytes"),
                            ("step temporaries", "temp_size_in_bytes"), ("aliased (donated)", "alias_size_in_bytes")):
            lines.append(f"  {label:<22}{_gib(getattr(m, attr, 0)):>14}")
        total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes - m.alias_size_in_bytes
        lines.append(f"  {'step total':<22}{_gib(total):>14}  (arguments + outputs + temporaries - aliased)")
    return "\n".join(lines)
