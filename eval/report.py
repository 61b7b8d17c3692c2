"""The paper's tables as Markdown, from the dicts `psr_eval.offline` computes (the body of report.md).

    table_i(success_table)                       Table I: successes per method x task, overall, Wilson 95%
    table_ii(ablations)                          Table II: action MSE / L1 per ablation x task
    stage1_table(stage1_by_task)                 Stage-1 MSE per target vs persistence and the ridge reference
    separations(success_table)                   which pairs of methods have non-overlapping intervals
    per_seed_table(per_seed)                     Table I's successes of each training seed
    knockout_table(knockout)                     each touch-using method with all touch knocked out, its drop
    seed_table(seed_ranges)                      every seed range and what it was used for

Pure string formatting; no model, no I/O. No einsums.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from typing import Any

from psr_eval.offline import intervals_overlap

from psr_jax.heldout import TARGETS


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _table(header: list[str], rows: list[list[str]]) -> str:
    return "\n".join([_row(header), _row(["---"] * len(header)), *(_row(r) for r in rows)])


def _cell(c: Mapping[str, Any]) -> str:
    lo, hi = c["wilson95"]
    return f"{c['successes']}/{c['trials']} ({100 * c['success_rate']:.1f}%, {100 * lo:.1f}–{100 * hi:.1f})"


def table_i(table: Mapping[str, Mapping[str, Any]]) -> str:
    """Rows = methods, columns = tasks then "overall"; each cell "s/n (rate%, Wilson lo–hi)"."""
    tasks = [t for t in next(iter(table.values())) if t != "overall"]
    rows = [[m, *(_cell(row[t]) for t in tasks), _cell(row["overall"])] for m, row in table.items()]
    return _table(["method", *tasks, "overall"], rows)


def table_ii(ablations: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """ablations[name][task] = {"mse", "l1"} -> rows = ablations, two columns (MSE, L1) per task."""
    tasks = list(next(iter(ablations.values())))
    header = ["ablation", *itertools.chain.from_iterable((f"{t} MSE", f"{t} L1") for t in tasks)]
    rows = [[a, *itertools.chain.from_iterable((f"{r[t]['mse']:.4f}", f"{r[t]['l1']:.4f}") for t in tasks)]
            for a, r in ablations.items()]
    return _table(header, rows)


def stage1_table(by_task: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """by_task[task][target] = {"mse", "persistence_mse", "relative_reduction", "ridge_mse",
    "ridge_relative_reduction"} -> one row per task x target; reductions are over persistence, the ridge
    columns (the linear reference of `psr eval stage1`) read "—" for a table written without them."""
    rows = []
    for task, table in by_task.items():
        for t in TARGETS:
            r = table[t]
            ridge = ([f"{r['ridge_mse']:.4f}", f"{100 * r['ridge_relative_reduction']:+.1f}%"] if "ridge_mse" in r
                     else ["—", "—"])
            rows.append([task, t, f"{r['mse']:.4f}", f"{r['persistence_mse']:.4f}", f"{100 * r['relative_reduction']:+.1f}%",
                         *ridge])
    return _table(["task", "target", "PSR MSE", "persistence MSE", "PSR reduction", "ridge MSE", "ridge reduction"], rows)


def separations(table: Mapping[str, Mapping[str, Any]], column: str = "overall") -> list[str]:
    """One line per pair of methods: whether their Wilson intervals in `column` overlap."""
    lines = []
    for a, b in itertools.combinations(table, 2):
        ca, cb = table[a][column], table[b][column]
        verdict = "overlap (not separated)" if intervals_overlap(ca, cb) else "do not overlap (separated)"
        lines.append(f"{a} vs {b} ({column}): {_cell(ca)} vs {_cell(cb)}: intervals {verdict}")
    return lines


def per_seed_table(per_seed: Mapping[str, Mapping[str, Mapping[str, list[int]]]]) -> str:
    """per_seed[method][task] = {"successes": [s0, s1, ...], "trials": [n0, ...]} -> one row per method,
    one cell per task: each training seed's successes ("38, 35, 40 of 40")."""
    tasks = list(next(iter(per_seed.values())))
    rows = []
    for m, row in per_seed.items():
        cells = []
        for t in tasks:
            n = sorted(set(row[t]["trials"]))
            cells.append(", ".join(str(x) for x in row[t]["successes"]) + f" of {'/'.join(map(str, n))}")
        rows.append([m, *cells])
    return _table(["method (successes per training seed)", *tasks], rows)


def knockout_table(knockout: Mapping[str, Any]) -> str:
    """knockout = {"full": success_table, "table": success_table, "drop_points": {m: {column: points}}} ->
    one row per method and column: as trained, knocked out, the drop in percentage points."""
    rows = []
    for m, row in knockout["table"].items():
        for col in row:
            rows.append([m, col, _cell(knockout["full"][m][col]), _cell(row[col]),
                         f"{knockout['drop_points'][m][col]:+.1f}"])
    return _table(["method", "task", "as trained", f"knockout {','.join(knockout['streams'])}", "drop (points)"], rows)


def seed_table(ranges: list[Mapping[str, str]]) -> str:
    return _table(["seeds", "used for"], [[r["seeds"], r["used_for"]] for r in ranges])
