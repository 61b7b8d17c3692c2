"""`psr data import`: a LeRobot or RLDS dataset -> our RLDS dataset plus norm stats (docs/data_import.md).

    psr data import --format lerobot --map map.json /data/lerobot/pusht /data/psr/pusht
    psr data import --format rlds --map openx.json --fps 30 --skip-bad-episodes /data/openx/1.0.0 /data/psr/openx

Shows a progress bar (episodes, frames/s) on stderr, prints the import report (episodes written and
skipped, frames, import speed) on stdout; bad input is one line on stderr and exit status 2, and leaves
nothing at OUT.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

from psr_jax.cli_types import positive_float
from psr_jax.data.importer import FORMATS, PAPER_FPS, PAPER_MIN_STEPS


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from psr_jax.data.episode import EpisodeError
    from psr_jax.data.importer import import_dataset
    from psr_jax.data.lerobot import LeRobotError
    from psr_jax.data.mapping import load_mapping
    from psr_jax.data.rlds import DatasetError

    bar: list[Any] = []

    def on_start(total: int) -> None:
        bar.append(tqdm(total=total, desc=f"import {args.format}", unit="ep", file=sys.stderr))

    def on_episode(report: Any) -> None:
        bar[0].update(1)
        bar[0].set_postfix(frames_per_s=f"{report.frames_per_second:.0f}", skipped=len(report.skipped))

    out = pathlib.Path(args.out)
    try:
        if out.exists() and not args.overwrite:
            raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
        if not pathlib.Path(args.src).is_dir():
            raise FileNotFoundError(f"source directory not found: {args.src}")
        mapping = load_mapping(args.map)
        report = import_dataset(args.src, out, fmt=args.format, mapping=mapping, fps=args.fps,
                                heldout_fraction=args.heldout_fraction, skip_bad_episodes=args.skip_bad_episodes,
                                min_steps=args.min_steps, image_size=args.image_size, overwrite=args.overwrite,
                                on_episode=on_episode, on_start=on_start)
    except (EpisodeError, DatasetError, LeRobotError, ValueError, FileExistsError, FileNotFoundError) as e:
        if bar:
            bar[0].close()
        sys.stderr.write(f"psr data import: {e}\n")
        return 2
    finally:
        if bar:
            bar[0].close()
    r = report.to_json()
    if args.json:
        sys.stdout.write(json.dumps(r, indent=2) + "\n")
    else:
        sys.stdout.write(
            f"imported {r['episodes_written']} of {r['episodes_read']} episodes ({r['num_skipped']} skipped) from {args.src} "
            f"to {out}: {r['source_frames']} source frames at {r['source_fps']:g} fps -> {r['frames']} frames at "
            f"{r['fps']:g} fps in {r['seconds']:.1f} s ({r['frames_per_second']:.0f} source frames/s)\n")
        for s in r["skipped"]:
            sys.stdout.write(f"  skipped {s['error']}\n")
        if r["heldout_note"]:
            sys.stdout.write(f"  {r['heldout_note']}\n")
        sys.stdout.write(f"  held out: {', '.join(r['heldout']) or 'none'}\n")
    return 0


def register(sub: Any) -> None:
    """Adds `import` to the `psr data` subcommands (called from `stats_cli.register`)."""
    p = sub.add_parser("import", help="import a LeRobot or RLDS dataset (mapping file) as our RLDS dataset + norm stats")
    p.add_argument("--format", required=True, choices=FORMATS, help="the source layout")
    p.add_argument("--map", required=True, metavar="MAP.json", help="mapping file (docs/data_import.md)")
    p.add_argument("src", help="source directory (LeRobot dataset root, or tfds/RLDS dataset directory)")
    p.add_argument("out", help="output dataset directory (must not exist unless --overwrite)")
    p.add_argument("--fps", type=positive_float, default=PAPER_FPS, help="target rate (default 30, the paper's)")
    p.add_argument("--heldout-fraction", type=float, default=0.1, help="per-task held-out fraction (default 0.1)")
    p.add_argument("--skip-bad-episodes", action="store_true", help="skip (and count) episodes that fail, instead of stopping")
    p.add_argument("--min-steps", type=int, default=PAPER_MIN_STEPS,
                   help=f"shortest episode after resampling (default {PAPER_MIN_STEPS} = max(k, p + 1) at the paper's horizons)")
    p.add_argument("--image-size", type=int, default=None, help="resize every camera to P x P (with padding)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_run)
