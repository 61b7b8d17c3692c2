"""Training throughput of both stages at `sim_tiny`: 1 CPU device vs 8 simulated CPU devices, side by side.

    python bench/train.py [--out FILE] [--data DATASET_DIR] [--steps-stage1 N] [--steps-stage2 N]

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

ROOT = pathlib.Path(__file__).resolve().parents[1]


def run(stage: str, devices: int, data: pathlib.Path, work: pathlib.Path, steps: int, mesh: str) -> dict:
    out = work / f"{stage}_{devices}"
    argv = [sys.executable, "-m", "psr_eval.cli", "train", stage, "--preset", "sim_tiny", "--data", str(data),
            "--out", str(out), "--steps", str(steps), "--fresh", "--eval-every", "0", "--save-every", "0",
            "--set", "data.eval_batches=0", "--set", "optimizer.warmup_steps=1", "--set",
            f"optimizer.decay_steps={steps + 1}"]
    if mesh:
        argv += ["--mesh", mesh]
    if stage == "stage2":
        argv += ["--init", "none"]
    flags = (f"--xla_force_host_platform_device_count={devices} --xla_cpu_collective_call_terminate_timeout_seconds=900 "
             "--xla_cpu_collective_timeout_seconds=900")  # a loaded machine can exceed XLA's 40 s rendezvous
    env = dict(os.environ, XLA_FLAGS=flags,
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.setdefault("MUJOCO_GL", "egl")
    load0 = os.getloadavg()[0]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr[-3000:]}")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rates = [r["steps_per_s"] for r in rows if "steps_per_s" in r][2:]
    m = re.search(r"compiling the Stage-\d step: done in ([\d.]+) s", proc.stderr)
    plan = re.search(r"step total\s+([\d.]+ [GM]iB)", proc.stderr)
    return {"stage": stage, "devices": devices, "mesh": mesh or "fsdp=all", "steps": steps,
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
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="psr-bench-train-") as tmp:
        work = pathlib.Path(tmp)
        data = pathlib.Path(args.data) if args.data else work / "dataset"
        if not args.data:
            subprocess.run([sys.executable, "-m", "psr_eval.cli", "sim", "generate", "--task", "plug_insertion",
                            "--episodes", "4", "--out", str(data), "--image-size", "64", "--heldout-fraction",
                            "0.25"], check=True, capture_output=True,
                           env=dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])))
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
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps({"table": table, "runs": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
