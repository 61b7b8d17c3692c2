"""Data-pipeline throughput: windows/s of the loader, sensor-only and with images, start-up and memory.

    python bench/data.py                          # synthetic sim-like dataset, paper window (h 12, k = p 30, 224 px)
    python bench/data.py --dataset DIR            # an existing dataset (e.g. from `psr sim generate`)
    python bench/data.py --scale paper --out bench_data.json     # 20 and 200 episodes x 600 steps, side by side
    python bench/data.py --scale paper --steps 60                # the same, 10x shorter episodes (disk / time)

`--scale paper` writes two synthetic sets, 20 and 200 episodes of `--steps` (default 600) steps, three
224 px cameras whose frames compress like camera images (a smooth scene with texture, panned over the
episode, plus per-pixel sensor noise; the stored bytes per image are printed), and measures each in a
fresh process (so `rss_gib`, the process's peak resident memory, is that scale's alone):

    windows_per_s_images    windows/s with the three cameras (batch 32, paper window)
    windows_per_s_sensors   windows/s without images
    startup_s               WindowLoader construction (index, norm stats, normalized sensor streams)
    rss_gib                 peak RSS of the measuring process
    cpu_ms_per_window_images, windows_per_s_images_2_own_cores
                            CPU time per window with images, and 2 / that: the rate on 2 cores of its
                            own (a loaded, shared host slows the wall-clock rate, not the work)

With `--steps` below 600 the startup and the sensor memory, which grow with the number of steps, are
also given scaled to 600 steps (`startup_s_at_600`, `rss_growth_gib_at_600`: linear in the steps; the
per-window cost does not depend on episode length, which is what the per-step store is for).

Throughput is measured on batches after the first (which pays for thread start-up), median of the
per-batch rates, with the prefetch thread running.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from psr_jax.data.loader import LoaderConfig, WindowLoader
from psr_jax.data.rlds import RLDSDataset, write_dataset
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import get_window_config

PAPER_EPISODES = (20, 200)
PAPER_STEPS = 600
KEYS = ("windows_per_s_images", "windows_per_s_sensors", "startup_s", "rss_gib")


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _throughput(ds: RLDSDataset, args: argparse.Namespace, with_images: bool) -> tuple[float, float, float]:
    """(windows/s, loader start-up s, CPU seconds per window) for one loader."""
    cfg = LoaderConfig(batch_size=args.batch_size, seed=0, with_images=with_images, prefetch=args.prefetch,
                       num_workers=args.workers)
    t0 = time.perf_counter()
    with WindowLoader(ds, get_window_config(args.window), cfg, process_index=0, process_count=1) as loader:
        setup = time.perf_counter() - t0
        next(loader)
        times = []
        cpu0 = _cpu_s()
        for _ in range(args.batches):
            t = time.perf_counter()
            next(loader)
            times.append(time.perf_counter() - t)
        cpu = (_cpu_s() - cpu0) / (args.batches * args.batch_size)
    # With prefetch, a batch's wait is the pipeline's steady-state period; the median ignores the warm-up.
    return args.batch_size / statistics.median(times), setup, cpu


def camera_like_frames(rng: np.random.Generator, num_steps: int, size: int) -> np.ndarray:
    """uint8[T, size, size, 3]: a textured scene panned across the episode plus per-pixel sensor noise.

    The scene is smooth colour blobs (bilinear upsampling of a coarse random grid) with 2 px texture, so
    that zlib / PNG see what they see in camera frames: no long repeats, noise in the low bits (PNG
    stores these frames in ~54 % of their raw size, as it does camera frames).
    """
    big = 2 * size
    coarse = rng.uniform(0, 255, (big // 16 + 2, big // 16 + 2, 3)).astype(np.float32)
    y = np.linspace(0, coarse.shape[0] - 1.001, big)
    y0, fy = y.astype(int), (y - y.astype(int))[:, None, None]
    fx = fy.transpose(1, 0, 2)
    rows = coarse[y0] * (1 - fy) + coarse[y0 + 1] * fy
    scene = rows[:, y0] * (1 - fx) + rows[:, y0 + 1] * fx
    scene += 4 * rng.standard_normal((big // 2, big // 2, 3), np.float32).repeat(2, 0).repeat(2, 1)
    out = np.empty((num_steps, size, size, 3), np.uint8)
    for t in range(num_steps):
        oy, ox = (t * size // max(num_steps, 1)), (t * size // (2 * max(num_steps, 1)))
        frame = scene[oy:oy + size, ox:ox + size] + rng.standard_normal((size, size, 3), np.float32)
        out[t] = np.clip(frame, 0, 255).astype(np.uint8)
    return out


def paper_episode(seed: int, num_steps: int, size: int = 224):
    ep = synthetic_episode("plug_insertion", seed, num_steps, image_size=1, joint_dim=14)
    rng = np.random.default_rng(seed)
    images = {cam: camera_like_frames(rng, num_steps, size) for cam in ep.images}
    return dataclasses.replace(ep, images=images).validate()


def _dir_bytes(path: pathlib.Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _peak_rss_gib() -> float:
    """This process's peak resident memory: VmHWM of its own address space (`ru_maxrss` is not: Linux carries
    the parent's high-water mark over fork + exec, so a child of the process that wrote the data reports
    the writer's memory)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2**30  # not Linux: KiB elsewhere too


def _measure(path: pathlib.Path, args: argparse.Namespace) -> dict[str, float]:
    ds = RLDSDataset(path)
    sensors, setup_s, _ = _throughput(ds, args, False)
    images, setup_i, cpu = _throughput(ds, args, True)
    rss = _peak_rss_gib()
    # On a shared, loaded host the wall-clock rate is the host's; the CPU time per window is the work
    # itself: 2 / cpu is what 2 cores of its own would give (the window threads release the GIL in zlib
    # and numpy; an upper bound where they do not overlap perfectly).
    return {"windows_per_s_images": round(images, 1), "windows_per_s_sensors": round(sensors, 1),
            "startup_s": round(min(setup_s, setup_i), 2), "rss_gib": round(rss, 3),
            "cpu_ms_per_window_images": round(1e3 * cpu, 2), "windows_per_s_images_2_own_cores": round(2 / cpu, 1)}


def _paper(args: argparse.Namespace) -> None:
    steps = args.steps or PAPER_STEPS
    root = pathlib.Path(args.workdir or tempfile.mkdtemp(prefix="psr_bench_data_"))
    episodes = tuple(int(x) for x in args.paper_episodes.split(","))
    results: dict[str, dict[str, float]] = {}
    info: dict[str, float | str] = {"steps": steps, "cameras": 3, "image_px": 224, "window": args.window,
                                    "batch_size": args.batch_size, "workers": args.workers, "cpus": os.cpu_count()}
    try:
        for n in episodes:
            path = root / f"paper_{n}x{steps}"
            if not (path / "psr_dataset.json").is_file():
                t = time.perf_counter()
                write_dataset(path, (paper_episode(s, steps) for s in range(n)), name="bench", heldout_fraction=0.0)
                dt = time.perf_counter() - t
                print(f"wrote {n} episodes x {steps} steps x 3 cameras 224 px in {dt:.0f} s "
                      f"({n * steps / dt:.1f} steps/s, incl. generating them)", flush=True)
            frames = n * steps * 3
            info["stored_bytes_per_image"] = round((path / "steps" / "train-images.array_record").stat().st_size / frames)
            info["dataset_bytes_per_image"] = round(_dir_bytes(path) / frames)  # + the RLDS episodes' copy
            info["raw_bytes_per_image"] = 224 * 224 * 3
            load = os.getloadavg()
            child = subprocess.run([sys.executable, __file__, "--dataset", str(path), "--measure-json",
                                    "--batch-size", str(args.batch_size), "--batches", str(args.batches),
                                    "--workers", str(args.workers), "--prefetch", str(args.prefetch),
                                    "--window", args.window], capture_output=True, text=True, check=False)
            if child.returncode:
                sys.exit(f"measuring {path} failed:\n{child.stderr}")
            results[str(n)] = json.loads(child.stdout.strip().splitlines()[-1]) | {
                "load_avg_before": [round(x, 2) for x in load]}
            print(f"  {n} episodes: {json.dumps(results[str(n)])}", flush=True)
    finally:
        if not args.workdir and not args.keep:
            import shutil

            shutil.rmtree(root, ignore_errors=True)
    small, large = (results[str(n)] for n in episodes)
    summary: dict[str, float] = {
        "images_ratio_large_vs_small": round(large["windows_per_s_images"] / small["windows_per_s_images"], 3),
        "rss_growth_gib": round(large["rss_gib"] - small["rss_gib"], 3),
    }
    if steps != PAPER_STEPS:
        f = PAPER_STEPS / steps
        summary |= {"scaled_by": f, "startup_s_at_600": {k: round(results[k]["startup_s"] * f, 1) for k in results},
                    "rss_growth_gib_at_600": round(summary["rss_growth_gib"] * f, 3)}
    print(f"stored bytes per image: {info['stored_bytes_per_image']} of {info['raw_bytes_per_image']} raw "
          f"({info['stored_bytes_per_image'] / info['raw_bytes_per_image']:.0%}; whole dataset with the RLDS episodes' "
          f"copy: {info['dataset_bytes_per_image']}); "
          f"{steps} steps per episode, batch {args.batch_size}, {args.workers} workers, {os.cpu_count()} cpus")
    print(f"{'':24}" + "".join(f"{f'{n} episodes':>14}" for n in episodes))
    for k in KEYS:
        print(f"{k:24}{small[k]:>14}{large[k]:>14}")
    print(json.dumps(summary))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps({"info": info, "results": results, "summary": summary}, indent=2))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", help="existing dataset directory (default: write a synthetic one)")
    p.add_argument("--scale", choices=("paper",), help="paper: 20 vs 200 episodes x 600 steps, camera-like 224 px frames")
    p.add_argument("--out", help="--scale paper: write the figures as JSON here")
    p.add_argument("--workdir", help="--scale paper: where the datasets go (kept, and reused if present)")
    p.add_argument("--keep", action="store_true", help="--scale paper: keep the temporary datasets")
    p.add_argument("--paper-episodes", default=",".join(map(str, PAPER_EPISODES)),
                   help="--scale paper: the two episode counts compared (default 20,200; smaller for a smoke run)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default 230; --scale paper: 600)")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--window", default="paper", help="window preset (psr_jax.data.windowing.PRESETS)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--prefetch", type=int, default=2)
    p.add_argument("--measure-json", action="store_true", help=argparse.SUPPRESS)  # the --scale paper child
    args = p.parse_args()

    if args.scale == "paper":
        _paper(args)
        return
    if args.measure_json:
        print(json.dumps(_measure(pathlib.Path(args.dataset), args)))
        return
    steps = args.steps or 230
    with tempfile.TemporaryDirectory() as tmp:
        if args.dataset:
            path = pathlib.Path(args.dataset)
        else:
            path = pathlib.Path(tmp) / "bench"
            eps = (synthetic_episode("plug_insertion", s, steps, image_size=args.image_size, joint_dim=14)
                   for s in range(args.episodes))
            t = time.perf_counter()
            write_dataset(path, eps, name="bench", heldout_fraction=0.0)
            dt = time.perf_counter() - t
            print(f"wrote {args.episodes} episodes x {steps} steps x 3 cameras {args.image_size} px in {dt:.2f} s "
                  f"({dt / args.episodes:.3f} s per episode, incl. generating them)")
        ds = RLDSDataset(path)
        print(f"window preset {args.window!r}, batch {args.batch_size}, {args.workers} worker threads, prefetch {args.prefetch}")
        for with_images in (False, True):
            rate, setup, _ = _throughput(ds, args, with_images)
            label = "with images" if with_images else "sensor-only"
            print(f"  {label:<12} {rate:10.1f} windows/s   (loader setup {setup:.2f} s)")


if __name__ == "__main__":
    main()
