"""Held-out metrics of a fully masked stream are null with count 0, and metrics.jsonl is strict JSON."""

from __future__ import annotations

import json

import numpy as np
from psr_train import evaluation, logs, run_files


def _strict(line: str):
    def refuse(name):
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(line, parse_constant=refuse)


def test_masked_stream_is_null_with_count_zero(tmp_path):
    # (sse_model, sse_persistence, count) per target, as `make_stage1_eval` returns them; efforts all masked.
    per_batch = {"ft": (np.float32(2.0), np.float32(4.0), np.float32(8.0)),
                 "effort": (np.float32(0.0), np.float32(0.0), np.float32(0.0)),
                 "displacement": (np.float32(1.0), np.float32(0.0), np.float32(2.0))}
    out = evaluation.stage1_heldout(lambda params, batch: per_batch, None, [0, 1])
    assert out["eval/ft/mse"] == 0.25 and out["eval/ft/persistence_mse"] == 0.5 and out["eval/ft/ratio"] == 0.5
    assert out["eval/ft/count"] == 16
    assert out["eval/effort/count"] == 0
    assert out["eval/effort/mse"] is None and out["eval/effort/persistence_mse"] is None and out["eval/effort/ratio"] is None
    assert out["eval/displacement/ratio"] is None and out["eval/displacement/mse"] == 0.5  # exact baseline: no ratio
    s2 = evaluation.stage2_heldout(lambda p, r, b: {"model": (0.0, 0.0, 0.0), "zero_action": (0.0, 0.0, 0.0)}, None, [0], rng=__import__("jax").random.key(0))
    assert s2["eval/count"] == 0 and s2["eval/action_mse"] is None and s2["eval/zero_action_l1"] is None

    log = logs.MetricsLog(tmp_path, resume_step=None)
    log.write({"step": 0, **out})
    log.write(logs.metrics_row(1, {"loss": np.float32(1.5)}, steps_per_s=float("nan")))
    log.close()
    rows = [_strict(line) for line in (tmp_path / run_files.METRICS).read_text().splitlines()]
    assert rows[0]["eval/effort/ratio"] is None and rows[0]["eval/effort/count"] == 0
    assert rows[1] == {"step": 1, "loss": 1.5, "steps_per_s": None}
