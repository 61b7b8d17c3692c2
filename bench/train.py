"""Training throughput: the `sim` preset against `sim_tiny`, and 1 CPU device vs 8 simulated ones, side by side.

    python bench/train.py [--out FILE] [--data DATASET_DIR] [--only presets|devices] [--steps-stage1 N]
                          [--steps-stage2 N] [--steps-sim N] [--steps-sim-tiny N]

Presets (issue 17): Stage 2 of `sim` (batch 32, 64 px native, PSR-VLA and pi05) and of `sim_tiny` (batch 8,
224 px, PSR-VLA) on one device. JSON keys `windows_per_s_stage2_sim` (PSR-VLA), `windows_per_s_stage2_sim_tiny`
(windows = steps/s x global batch), `compile_s_stage2_sim_psr_vla`, `compile_s_stage2_sim_pi05`, their ratios
and each run's seconds per step. Goals: sim >= 20x the windows/s of sim_tiny; PSR-VLA's compile <= 1.5x pi05's.

Each of the four runs (stage x device count) is a `psr train` subprocess (the simulated device count is
set through XLA_FLAGS before jax starts), run one after another, with no held-out evaluation
(data.eval_batches=0) and one checkpoint at the end. steps/s is the median over the logged steps after the
first two (compile excluded: the compile time is reported separately from the run's own announcement).
Without --data a small dataset is generated first (psr sim generate, 4 episodes, 64 px).

The 8 simulated devices share the same CPU cores as the 1-device run, so the ratio shows the sharding
overhead on one machine, not a speed-up; report the load average next to the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile

from psr_train.run_files import CONFIG, METRICS

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run(stage: str, devices: int, data: pathlib.Path, work: pathlib.Path, steps: int, mesh: str,
        preset: str = "sim_tiny", method: str = "psr_vla") -> dict:
    out = work / f"{stage}_{devices}_{preset}_{method}"
    argv = [sys.executable, "-m", "psr_eval.programs.cli", "train", stage, "--preset", preset, "--data", str(data),
            "--out", str(out), "--steps", str(steps), "--fresh", "--eval-every", "0", "--save-every", "0", "--log-every", "1",
            "--set", "data.eval_batches=0", "--set", "optimizer.warmup_steps=1", "--set",
            f"optimizer.decay_steps={steps + 1}"]
    if mesh:
        argv += ["--mesh", mesh]
    if stage == "stage2":
        argv += ["--init", "none", "--method", method]
    flags = (f"--xla_force_host_platform_device_count={devices} --xla_cpu_collective_call_terminate_timeout_seconds=900 "
             "--xla_cpu_collective_timeout_seconds=900")  # a loaded machine can exceed XLA's 40 s rendezvous
    env = dict(os.environ, XLA_FLAGS=flags,
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.setdefault("MUJOCO_GL", "egl")
    load0 = os.getloadavg()[0]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr[-3000:]}")
    rows = [json.loads(line) for line in (out / METRICS).read_text().splitlines() if line.strip()]
    rates = [r["steps_per_s"] for r in rows if "steps_per_s" in r][2:]
    m = re.search(r"compiling the Stage-\d step: done in ([\d.]+) s", proc.stderr)
    plan = re.search(r"step total\s+([\d.]+ [GM]iB)", proc.stderr)
    batch = json.loads((out / CONFIG).read_text())["data"]["batch_size"]
    return {"stage": stage, "devices": devices, "mesh": mesh or "fsdp=all", "steps": steps, "preset": preset,
            "method": method, "batch_size": batch,
            "steps_per_s": statistics.median(rates) if rates else float("nan"),
            "compile_s": float(m.group(1)) if m else None, "step_memory_per_device": plan.group(1) if plan else None,
            "load_avg_1m": [load0, os.getloadavg()[0]]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=None, help="JSON file for the results")
    p.add_argument("--data", default=None, help="dataset directory (default: generate 4 episodes at 64 px)")
    p.add_argument("--steps-stage1", type=int, default=12)
    p.add_argument("--steps-stage2", type=int, default=6)
    p.add_argument("--mesh8", default="batch=2,fsdp=4", help="mesh of the 8-device runs")
    p.add_argument("--steps-sim", type=int, default=12, help="Stage-2 steps of each sim run")
    p.add_argument("--steps-sim-tiny", type=int, default=6, help="Stage-2 steps of the sim_tiny run")
    p.add_argument("--only", choices=("presets", "devices"), default=None, help="run one of the two comparisons")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="psr-bench-train-") as tmp:
        work = pathlib.Path(tmp)
        data = pathlib.Path(args.data) if args.data else work / "dataset"
        if not args.data:
            subprocess.run([sys.executable, "-m", "psr_eval.programs.cli", "sim", "generate", "--task", "plug_insertion",
                            "--episodes", "4", "--out", str(data), "--image-size", "64", "--heldout-fraction",
                            "0.25"], check=True, capture_output=True,
                           env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])))
        report: dict = {}
        if args.only != "devices":
            report.update(compare_presets(data, work, args.steps_sim, args.steps_sim_tiny))
        if args.only != "presets":
            report.update(compare_devices(data, work, args))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    return 0


def compare_presets(data: pathlib.Path, work: pathlib.Path, steps_sim: int, steps_tiny: int) -> dict:
    """Stage 2 of sim (PSR-VLA, pi05) and sim_tiny (PSR-VLA) on one device, one after another."""
    runs = {"sim_psr_vla": run("stage2", 1, data, work, steps_sim, "", "sim", "psr_vla"),
            "sim_pi05": run("stage2", 1, data, work, steps_sim, "", "sim", "pi05"),
            "sim_tiny_psr_vla": run("stage2", 1, data, work, steps_tiny, "", "sim_tiny", "psr_vla")}
    for r in runs.values():
        r["windows_per_s"] = r["steps_per_s"] * r["batch_size"]
        r["s_per_step"] = 1.0 / r["steps_per_s"]
    sim, pi05, tiny = runs["sim_psr_vla"], runs["sim_pi05"], runs["sim_tiny_psr_vla"]
    out = {"windows_per_s_stage2_sim": sim["windows_per_s"], "windows_per_s_stage2_sim_tiny": tiny["windows_per_s"],
           "compile_s_stage2_sim_psr_vla": sim["compile_s"], "compile_s_stage2_sim_pi05": pi05["compile_s"],
           "windows_ratio_sim_vs_sim_tiny": sim["windows_per_s"] / tiny["windows_per_s"],
           "compile_ratio_sim_psr_vla_vs_pi05": sim["compile_s"] / pi05["compile_s"],
           "s_per_step_stage2_sim_psr_vla": sim["s_per_step"], "s_per_step_stage2_sim_pi05": pi05["s_per_step"],
           "s_per_step_stage2_sim_tiny": tiny["s_per_step"], "preset_runs": runs}
    print(f"\n{'stage 2, 1 device':<22}{'batch':>6}{'s/step':>9}{'windows/s':>11}{'compile s':>11}   load (1 min)")
    for name, r in runs.items():
        print(f"{name:<22}{r['batch_size']:>6}{r['s_per_step']:>9.3f}{r['windows_per_s']:>11.1f}"
              f"{r['compile_s'] or float('nan'):>11.1f}   {r['load_avg_1m'][0]:.1f} -> {r['load_avg_1m'][1]:.1f}")
    print(f"sim / sim_tiny windows/s: {out['windows_ratio_sim_vs_sim_tiny']:.1f}x (goal >= 20x); sim compile "
          f"psr_vla / pi05: {out['compile_ratio_sim_psr_vla_vs_pi05']:.2f}x (goal <= 1.5x)")
    return out


def compare_devices(data: pathlib.Path, work: pathlib.Path, args: argparse.Namespace) -> dict:
    results = []
    for stage, steps in (("stage1", args.steps_stage1), ("stage2", args.steps_stage2)):
        for devices, mesh in ((1, ""), (8, args.mesh8)):
            results.append(run(stage, devices, data, work, steps, mesh))
            print(f"  {stage} on {devices} device(s): {results[-1]['steps_per_s']:.3f} steps/s", flush=True)
    print(f"\n{'stage':<8}{'1 device':>14}{'8 devices':>14}{'8 / 1':>8}   (steps/s at global batch 8; load "
          f"{results[0]['load_avg_1m'][0]:.1f} -> {results[-1]['load_avg_1m'][1]:.1f})")
    table = {}
    for stage in ("stage1", "stage2"):
        one, eight = (next(r for r in results if r["stage"] == stage and r["devices"] == d) for d in (1, 8))
        ratio = eight["steps_per_s"] / one["steps_per_s"]
        table[stage] = {"steps_per_s_1_device": one["steps_per_s"], "steps_per_s_8_devices": eight["steps_per_s"],
                        "ratio_8_vs_1": ratio}
        print(f"{stage:<8}{one['steps_per_s']:>14.3f}{eight['steps_per_s']:>14.3f}{ratio:>8.2f}")
    return {"table": table, "runs": results}


if __name__ == "__main__":
    sys.exit(main())
