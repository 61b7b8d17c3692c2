"""Data-pipeline throughput: windows/s of the loader, sensor-only and with images.

    python bench/data.py                          # synthetic sim-like dataset, paper window (h 12, k = p 30, 224 px)
    python bench/data.py --dataset DIR            # an existing dataset (e.g. from `psr sim generate`)
    python bench/data.py --workers 4 --batches 20

The synthetic dataset mimics the simulation suite: three 128 px cameras, 12 F/T channels, 14 joints,
230 steps per episode. Throughput is measured on batches after the first (which pays for thread start-up
and the record cache), median of the per-batch rates, with the prefetch thread running.
"""

from __future__ import annotations

import argparse
import pathlib
import statistics
import tempfile
import time

from psr_jax.data.loader import LoaderConfig, WindowLoader
from psr_jax.data.rlds import RLDSDataset, write_dataset
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import get_window_config


def _throughput(ds: RLDSDataset, args: argparse.Namespace, with_images: bool) -> tuple[float, float]:
    cfg = LoaderConfig(batch_size=args.batch_size, seed=0, with_images=with_images, prefetch=args.prefetch,
                       num_workers=args.workers)
    t0 = time.perf_counter()
    with WindowLoader(ds, get_window_config(args.window), cfg, process_index=0, process_count=1) as loader:
        setup = time.perf_counter() - t0
        next(loader)
        times = []
        for _ in range(args.batches):
            t = time.perf_counter()
            next(loader)
            times.append(time.perf_counter() - t)
    # With prefetch, a batch's wait is the pipeline's steady-state period; the median ignores the warm-up.
    return args.batch_size / statistics.median(times), setup


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", help="existing dataset directory (default: write a synthetic one)")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--steps", type=int, default=230)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--window", default="paper", help="window preset (psr_jax.data.windowing.PRESETS)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--prefetch", type=int, default=2)
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        if args.dataset:
            path = pathlib.Path(args.dataset)
        else:
            path = pathlib.Path(tmp) / "bench"
            eps = (synthetic_episode("plug_insertion", s, args.steps, image_size=args.image_size, joint_dim=14)
                   for s in range(args.episodes))
            t = time.perf_counter()
            write_dataset(path, eps, name="bench", heldout_fraction=0.0)
            dt = time.perf_counter() - t
            print(f"wrote {args.episodes} episodes x {args.steps} steps x 3 cameras {args.image_size} px in {dt:.2f} s "
                  f"({dt / args.episodes:.3f} s per episode, incl. generating them)")
        ds = RLDSDataset(path)
        print(f"window preset {args.window!r}, batch {args.batch_size}, {args.workers} worker threads, prefetch {args.prefetch}")
        for with_images in (False, True):
            rate, setup = _throughput(ds, args, with_images)
            label = "with images" if with_images else "sensor-only"
            print(f"  {label:<12} {rate:10.1f} windows/s   (loader setup {setup:.2f} s)")


if __name__ == "__main__":
    main()
