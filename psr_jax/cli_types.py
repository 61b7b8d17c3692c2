"""argparse `type=` functions shared by every `psr` subcommand: one wording for a bad number everywhere.

Each raises argparse.ArgumentTypeError, which argparse prints as one line (`argument --x: ...`) and exit 2.
"""

from __future__ import annotations

import argparse
import math


def positive_int(value: str) -> int:
    """An integer >= 1 (steps, episodes, batch sizes)."""
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return n


def nonnegative_int(value: str) -> int:
    """An integer >= 0 (seeds, `--save-every 0`: never)."""
    n = int(value)
    if n < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return n


def positive_float(value: str) -> float:
    """A number > 0 (rates, sizes)."""
    x = float(value)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value}")
    return x


def nonnegative_float(value: str) -> float:
    """A finite number >= 0 (noise levels, decay rates)."""
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value!r}") from None
    if not (math.isfinite(x) and x >= 0):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {value!r}")
    return x
