"""The one console entry point, `psr`.

Each subcommand lives in the package that owns it and exposes `register(subparsers)`; this file only
wires them together, importing each owner lazily so `psr --help` stays fast.

Errors: `main` runs every subcommand under one handler. Expected failures (`openpi_bridge.errors`:
`ExpectedError` and its subclasses, e.g. `DatasetError`, `CheckpointFormatError`, `PolicyFormatError`,
`ConfigError`, plus the path errors `FileNotFoundError`, `FileExistsError`, ...) print one line
`psr <command>: <message>` on stderr and exit 2; anything else is a bug and keeps its traceback.
`--debug` (before or after the subcommand) shows the traceback of expected failures too. A new
subcommand needs nothing of its own: it raises a marked error (see `openpi_bridge/errors.py`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from openpi_bridge.errors import EXPECTED_ERRORS, one_line

# (subcommand name, module that defines `register(subparsers)`).
_SUBCOMMANDS: tuple[tuple[str, str], ...] = (
    ("parity", "psr_jax.parity_cli"),
    ("params", "psr_jax.params_cli"),
    ("data", "psr_jax.data.stats_cli"),
    ("sim", "psr_eval.sim.cli"),
    ("demo", "psr_eval.programs.demo"),
    ("train", "psr_train.run"),
    ("plan", "psr_train.plan"),
    ("serve", "psr_train.serve"),
    ("eval", "psr_eval.eval_cli"),
    ("reproduce", "psr_eval.programs.reproduce"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="psr", description="PSR-VLA in JAX: pi0.5 parity, training, evaluation.")
    sub = parser.add_subparsers(dest="command", required=True)
    for _, module in _SUBCOMMANDS:
        importlib.import_module(module).register(sub)
    parser.add_argument("--debug", action="store_true", help="show the traceback of expected errors too")
    _add_debug_flag(parser)
    return parser


def _add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """`--debug` and the command's name (`psr sim eval`, for error lines) on every subcommand's parser."""
    parser.set_defaults(_psr_prog=parser.prog)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                if "--debug" not in child._option_string_actions:
                    # SUPPRESS: absent, it leaves the top-level flag's value alone.
                    child.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                                       help="show the traceback of expected errors too")
                _add_debug_flag(child)


def main(argv: list[str] | None = None) -> int:
    # MuJoCo picks its OpenGL backend when first imported, and building the parser imports it (the sim
    # subcommands' task list): render offscreen with EGL unless the user chose a backend.
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except EXPECTED_ERRORS as err:
        if args.debug:
            raise
        sys.stderr.write(f"{args._psr_prog}: {one_line(err)}\n")
        return 2


if __name__ == "__main__":
    sys.exit(main())
