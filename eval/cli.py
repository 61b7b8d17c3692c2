"""The one console entry point, `psr`.

Each subcommand lives in the package that owns it and exposes `register(subparsers)`; this file only
wires them together, importing each owner lazily so `psr --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# (subcommand name, module that defines `register(subparsers)`).
_SUBCOMMANDS: tuple[tuple[str, str], ...] = (
    ("parity", "openpi_bridge.parity"),
    ("params", "psr_jax.params_cli"),
    ("data", "psr_jax.data.stats_cli"),
    ("sim", "psr_eval.sim.cli"),
    ("demo", "psr_train.demo"),
    ("train", "psr_train.run"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="psr", description="PSR-VLA in JAX: pi0.5 parity, training, evaluation.")
    sub = parser.add_subparsers(dest="command", required=True)
    for _, module in _SUBCOMMANDS:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    # MuJoCo picks its OpenGL backend when first imported, and building the parser imports it (the sim
    # subcommands' task list): render offscreen with EGL unless the user chose a backend.
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
