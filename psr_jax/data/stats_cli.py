"""`psr data stats DIR`: what a dataset holds (episodes per split and task, channel ranges, q01/q99).

    psr data stats /data/plug            # tables on stdout
    psr data stats /data/plug --json     # the same as one JSON object
    psr data stats /data/plug --recompute   # first recompute the norm stats (one streaming pass, training split)

`psr data import` (import_cli.py) is registered here too.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from typing import Any

import numpy as np

from psr_jax.data.delta_actions import STORED_HORIZONS, chunk_deltas, delta_key
from psr_jax.data.normalization import NORM_KEYS, displacement_key, terminal_displacements
from psr_jax.data.rlds import RLDSDataset


def dataset_stats(path: str) -> dict[str, Any]:
    """Counts per split and task, and per task and stream: per-channel min / max over every episode
    of the dataset, and the stored q01 / q99 (training split only)."""
    ds = RLDSDataset(path)
    counts: dict[str, dict[str, dict[str, int]]] = {}
    for e in ds.manifest["episodes"]:
        c = counts.setdefault(e["split"], {}).setdefault(e["task"], {"episodes": 0, "successes": 0, "steps": 0})
        c["episodes"] += 1
        c["successes"] += int(e["success"])
        c["steps"] += e["num_steps"]
    lo: dict[str, dict[str, np.ndarray]] = {}
    hi: dict[str, dict[str, np.ndarray]] = {}
    for ep in ds.sensor_episodes():
        task_lo, task_hi = lo.setdefault(ep.task, {}), hi.setdefault(ep.task, {})
        for field in NORM_KEYS:
            x = getattr(ep, field)
            task_lo[field] = np.minimum(task_lo.get(field, np.inf), x.min(axis=0))
            task_hi[field] = np.maximum(task_hi.get(field, -np.inf), x.max(axis=0))
    channels: dict[str, dict[str, Any]] = {}
    for task in ds.tasks:
        stats = ds.norm_stats(task)
        channels[task] = {
            field: {"min": lo[task][field].tolist(), "max": hi[task][field].tolist(),
                    "q01": stats[key].q01.tolist(), "q99": stats[key].q99.tolist(), "norm_stats_key": key}
            for field, key in NORM_KEYS.items()
        }
    return {"path": str(ds.path), "name": ds.manifest["name"], "spec": ds.manifest["spec"],
            "split_rule": ds.manifest["split_rule"], "counts": counts, "channels": channels}


def format_stats(s: dict[str, Any]) -> str:
    spec = s["spec"]
    lines = [f"dataset {s['name']!r} at {s['path']}",
             f"  cameras {', '.join(spec['cameras'])} at {spec['image_size'][0]}x{spec['image_size'][1]}; "
             f"ft {spec['ft_channels']}, joints {spec['joint_dim']}, effort {spec['effort_channels']}, actions {spec['action_dim']}",
             f"  split rule {s['split_rule']}", "", f"  {'split':<8} {'task':<24} {'episodes':>8} {'successes':>9} {'steps':>8}"]
    for split, tasks in s["counts"].items():
        for task, c in sorted(tasks.items()):
            lines.append(f"  {split:<8} {task:<24} {c['episodes']:>8} {c['successes']:>9} {c['steps']:>8}")
    for task, fields in s["channels"].items():
        lines += ["", f"  task {task}: per-channel range over all episodes; q01/q99 of the training split"]
        for field, v in fields.items():
            lines.append(f"    {field} (norm_stats key {v['norm_stats_key']!r})")
            lines.append(f"      {'ch':>3} {'min':>10} {'max':>10} {'q01':>10} {'q99':>10}")
            for i, row in enumerate(zip(v["min"], v["max"], v["q01"], v["q99"], strict=True)):
                lines.append(f"      {i:>3} " + " ".join(f"{x:>10.4g}" for x in row))
    return "\n".join(lines)


def recompute_norm_stats(path: str, *, k: int | None = None) -> dict[str, str]:
    """Recomputes every task's norm stats from the training split in one streaming pass (the quantile
    sketch of `quantiles.py`, one episode in memory at a time), rewrites norm_stats/<task>/norm_stats.json
    and the manifest's `norm_stats` entry (each file atomically). Returns {task: stats file}."""
    import pathlib

    from openpi_bridge.norm_stats import save_norm_stats
    from psr_jax.data.quantiles import DEFAULT_K, TaskSketches
    from psr_jax.data.rlds import MANIFEST, NORM_STATS_DIR, TRAIN

    ds = RLDSDataset(path)
    # The terminal-displacement stats are recomputed for the horizons the old stats had (keys
    # displacement_p{p}); a dataset written elsewhere, with none, gets the paper's p = 30. The same for the
    # delta-action stats (actions_delta_k{k}; none: STORED_HORIZONS, as write_dataset stores).
    horizons: dict[str, tuple[int, ...]] = {}
    action_horizons: dict[str, tuple[int, ...]] = {}
    for task in ds.tasks:
        try:
            old = ds.norm_stats(task)
        except Exception:  # missing or unreadable: that is what a recompute is for
            old = {}
        found = sorted(int(m.group(1)) for key in old if (m := re.fullmatch(r"displacement_p(\d+)", key)))
        horizons[task] = tuple(found) or (30,)
        found = sorted(int(m.group(1)) for key in old if (m := re.fullmatch(r"actions_delta_k(\d+)", key)))
        action_horizons[task] = tuple(found) or STORED_HORIZONS
    sketches = TaskSketches(k or DEFAULT_K)
    for ep in ds.sensor_episodes(TRAIN):
        for field, key in NORM_KEYS.items():
            sketches.add(ep.task, key, getattr(ep, field))
        for p in horizons.get(ep.task, (30,)):
            if ep.num_steps > p:
                sketches.add(ep.task, displacement_key(p), terminal_displacements(ep.joint_state, p))
        for k_a in action_horizons.get(ep.task, STORED_HORIZONS):
            sketches.add(ep.task, delta_key(k_a), chunk_deltas(ep.action, ep.joint_state, k_a))
    paths = {}
    for task, stats in sorted(sketches.norm_stats().items()):
        rel = pathlib.Path(NORM_STATS_DIR) / task / "norm_stats.json"
        save_norm_stats(ds.path / rel, stats)
        paths[task] = str(rel)
    manifest = dict(ds.manifest, norm_stats=paths)
    tmp = ds.path / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    tmp.replace(ds.path / MANIFEST)
    return paths


def _run(args: argparse.Namespace) -> int:
    # Expected failures (DatasetError, a missing path) propagate to `psr`'s one handler: one line, exit 2
    # (`--debug`: the traceback).
    if args.recompute:
        recompute_norm_stats(args.dir)
    s = dataset_stats(args.dir)
    sys.stdout.write((json.dumps(s, indent=2) if args.json else format_stats(s)) + "\n")
    return 0


def _migrate(args: argparse.Namespace) -> int:
    from psr_jax.data.rlds import migrate_dataset

    entry = migrate_dataset(args.dir)
    counts = ", ".join(f"{s}: {c['episodes']} episodes, {c['steps']} steps" for s, c in entry["splits"].items())
    sys.stdout.write(f"wrote the per-step store of {args.dir} ({counts})\n")
    return 0


def register(subparsers: Any) -> None:
    from psr_jax.data import import_cli

    data = subparsers.add_parser("data", help="inspect and import RLDS datasets")
    sub = data.add_subparsers(dest="data_command", required=True)
    stats = sub.add_parser("stats", help="episode counts per split/task, channel ranges, q01/q99")
    stats.add_argument("dir", help="dataset directory (written by write_dataset / psr sim generate)")
    stats.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    stats.add_argument("--recompute", action="store_true",
                       help="recompute the norm stats from the training split first (one streaming pass) and rewrite them")
    stats.set_defaults(func=_run)
    migrate = sub.add_parser("migrate", help="add the per-step store (one step's images per read) to an older dataset")
    migrate.add_argument("dir", help="dataset directory (written by write_dataset before the store existed)")
    migrate.set_defaults(func=_migrate)
    import_cli.register(sub)
