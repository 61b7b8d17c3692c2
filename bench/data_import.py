"""Import speed of `psr data import` (source frames/s: decode, map, resample to 30 fps, write, norm stats).

    python bench/data_import.py --rlds-episodes 20 --rlds-steps 300      # an Open-X-like tfrecord dataset
    python bench/data_import.py --rlds-episodes 20 --rlds-format array_record --keep DIR   # the same, array_record
    python bench/data_import.py --rlds-src DIR                           # an existing Open-X-like dataset
    python bench/data_import.py --lerobot DIR --lerobot-map MAP.json     # an existing LeRobot dataset

The Open-X-like dataset is tests/test_data_import_rlds.py's (forces [T, 50, 6] at 20 Hz reduced by a
mean, a 7-dim state, a 4-dim action, one PNG camera of --image px and an unmapped PNG depth camera); it
is written first (not timed), without TensorFlow. A bigger
LeRobot dataset comes from tests/fixtures/lerobot/make_fixture.py (--episodes/--length/--size/--fps, in
a venv with `lerobot`). Prints one JSON object per format, with the machine's load average.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile

from psr_jax.data.importer import import_dataset
from psr_jax.data.mapping import ImportMapping, load_mapping


def _run(fmt: str, src: str, mapping: ImportMapping, out: pathlib.Path) -> dict:
    load = os.getloadavg()
    report = import_dataset(src, out, fmt=fmt, mapping=mapping, heldout_fraction=0.1)
    r = report.to_json()
    return {"format": fmt, "source": src, "episodes": r["episodes_written"], "source_frames": r["source_frames"],
            "frames_written": r["frames"], "source_fps": r["source_fps"], "seconds": round(r["seconds"], 2),
            "frames_per_second": r["frames_per_second"], "load_before": [round(x, 2) for x in load],
            "load_after": [round(x, 2) for x in os.getloadavg()]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rlds-episodes", type=int, default=0, help="Open-X-like episodes to write and import (0: skip)")
    ap.add_argument("--rlds-steps", type=int, default=300)
    ap.add_argument("--image", type=int, default=128, help="camera side of the Open-X-like dataset")
    ap.add_argument("--rlds-format", choices=("tfrecord", "array_record"), default="tfrecord")
    ap.add_argument("--rlds-src", help="import this Open-X-like dataset (written by an earlier --keep) instead")
    ap.add_argument("--keep", help="write the Open-X-like dataset here (kept) instead of a temporary directory")
    ap.add_argument("--lerobot", help="a LeRobot dataset root to import")
    ap.add_argument("--lerobot-map", default=str(pathlib.Path(__file__).parents[1] / "tests/fixtures/lerobot/map.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        if args.rlds_episodes or args.rlds_src:
            sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "tests"))
            from test_data_import_rlds import MAPPING, openx_dataset

            src = args.rlds_src or openx_dataset(pathlib.Path(args.keep or tmp) / "tfds", args.rlds_episodes,
                                                 args.rlds_steps, args.image,
                                                 shards=0 if args.rlds_format == "array_record" else 2)
            print(json.dumps(_run("rlds", src, ImportMapping.from_dict(MAPPING), tmp / "rlds_out")))
        if args.lerobot:
            print(json.dumps(_run("lerobot", args.lerobot, load_mapping(args.lerobot_map), tmp / "lerobot_out")))


if __name__ == "__main__":
    main()
