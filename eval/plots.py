"""PNG figures of the evaluation: Stage-1 forecasts over the horizon, success rates, ablation errors.

All functions take plain arrays/dicts (no model), write one PNG with matplotlib's Agg backend (no display
needed) and return its path. Physical units are the caller's: `unnormalize` maps a normalized stream
back with the task's openpi quantile stats (`openpi_bridge.norm_stats.quantile_unnormalize`).

No einsums; shape letters: p prediction horizon, C channels.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | pathlib.Path) -> pathlib.Path:
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    _pyplot().close(fig)
    return path


def unnormalize(x: Any, stats: Any, key: str) -> np.ndarray:
    """A normalized stream [..., C] in physical units with openpi quantile stats."""
    from openpi_bridge.norm_stats import quantile_unnormalize

    return np.asarray(quantile_unnormalize(np.asarray(x, np.float32), stats, key=key))


def plot_forecast(
    path: str | pathlib.Path,
    measured: Any,
    predicted: Any,
    *,
    fps: float,
    unit: str,
    title: str,
    channel_names: Sequence[str] | None = None,
    valid: Any = None,
    max_channels: int = 12,
) -> pathlib.Path:
    """Measured vs predicted signals over the horizon, one panel per channel: measured/predicted [p, C]
    in physical units, time axis in seconds (step i at (i + 1) / fps), `valid` [p] hides steps past the end."""
    measured, predicted = np.asarray(measured, np.float64), np.asarray(predicted, np.float64)
    if measured.shape != predicted.shape or measured.ndim != 2:
        raise ValueError(f"plot_forecast: measured and predicted must both be [p, C], got {measured.shape} and {predicted.shape}")
    p, c = measured.shape
    if valid is not None:
        keep = np.asarray(valid, bool)
        measured, predicted = np.where(keep[:, None], measured, np.nan), np.where(keep[:, None], predicted, np.nan)
    c = min(c, max_channels)
    names = list(channel_names) if channel_names is not None else [f"ch{i}" for i in range(c)]
    cols = min(c, 4)
    rows = math.ceil(c / cols)
    plt = _pyplot()
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False, sharex=True)
    t = (np.arange(p) + 1) / fps
    for i, ax in enumerate(axes.flat):
        if i >= c:
            ax.axis("off")
            continue
        ax.plot(t, measured[:, i], color="black", label="measured")
        ax.plot(t, predicted[:, i], color="tab:red", linestyle="--", label="predicted")
        ax.set_title(f"{names[i]} [{unit}]", fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_success_rates(path: str | pathlib.Path, table: Mapping[str, Mapping[str, Any]], *, title: str = "") -> pathlib.Path:
    """Grouped bars of success rate per task (x) and method (colour) with 95% Wilson intervals as error
    bars; `table` is `psr_eval.offline.success_table`'s output (the "overall" column included)."""
    methods = list(table)
    if not methods:
        raise ValueError("plot_success_rates: empty table")
    tasks = list(next(iter(table.values())))
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(tasks) * max(1, len(methods)) / 2, 3.2))
    width = 0.8 / len(methods)
    x = np.arange(len(tasks))
    for j, m in enumerate(methods):
        rate = np.array([table[m][t]["success_rate"] for t in tasks])
        lo = np.array([table[m][t]["wilson95"][0] for t in tasks])
        hi = np.array([table[m][t]["wilson95"][1] for t in tasks])
        ax.bar(x + (j - (len(methods) - 1) / 2) * width, rate, width, label=m,
               yerr=np.stack([rate - lo, hi - rate]), capsize=2)
    ax.set_xticks(x, tasks, fontsize=8, rotation=15)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson)")
    ax.legend(fontsize=7, ncol=min(4, len(methods)))
    if title:
        ax.set_title(title, fontsize=10)
    return _save(fig, path)


def plot_ablations(
    path: str | pathlib.Path, results: Mapping[str, Mapping[str, Mapping[str, float]]], *, title: str = ""
) -> pathlib.Path:
    """Action MSE and L1 bars per ablation (colour) and task (x): results[ablation][task] = {"mse", "l1"}."""
    ablations = list(results)
    if not ablations:
        raise ValueError("plot_ablations: empty results")
    tasks = list(next(iter(results.values())))
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 2.2 * len(tasks), 3.0))
    width = 0.8 / len(ablations)
    x = np.arange(len(tasks))
    for ax, metric in zip(axes, ("mse", "l1"), strict=True):
        for j, a in enumerate(ablations):
            ax.bar(x + (j - (len(ablations) - 1) / 2) * width, [results[a][t][metric] for t in tasks], width, label=a)
        ax.set_xticks(x, tasks, fontsize=8)
        ax.set_ylabel(f"action {metric.upper()} (normalized)")
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


# Units of the Stage-1 streams in the sim suite and on the paper's robot.
FT_UNIT = "N, N·m"  # forces then torques of each 6-axis wrist sensor
EFFORT_UNIT = "N·m"


def plot_stage1_windows(
    out_dir: str | pathlib.Path,
    examples: Sequence[tuple[Mapping[str, Any], Any]],
    norm_stats: Mapping[str, Any],
    *,
    fps: float,
    max_windows: int = 3,
) -> list[pathlib.Path]:
    """Predicted vs measured future F/T and joint effort over the horizon in physical units for the first
    `max_windows` windows of `examples` ((batch, Predictions) pairs, e.g. `offline.evaluate_stage1(keep=)`),
    with the task's openpi stats `norm_stats["ft"]` / `norm_stats["joint_effort"]`. Files:
    OUT/stage1_window{i}_ft.png and OUT/stage1_window{i}_effort.png."""
    out_dir = pathlib.Path(out_dir)
    paths: list[pathlib.Path] = []
    i = 0
    for batch, pred in examples:
        for b in range(np.shape(batch["future_ft"])[0]):
            if i >= max_windows:
                return paths
            valid = np.asarray(batch["future_mask"])[b]
            for stream, target, predicted, unit in (
                ("ft", batch["future_ft"], pred.future_ft, FT_UNIT),
                ("joint_effort", batch["future_effort"], pred.future_effort, EFFORT_UNIT),
            ):
                stats = norm_stats[stream]
                measured = unnormalize(np.asarray(target)[b], stats, stream)
                forecast = unnormalize(np.asarray(predicted)[b], stats, stream)
                name = "ft" if stream == "ft" else "effort"
                paths.append(plot_forecast(out_dir / f"stage1_window{i}_{name}.png", measured, forecast, fps=fps,
                                           unit=unit, title=f"held-out window {i}: {name}", valid=valid))
            i += 1
    return paths
