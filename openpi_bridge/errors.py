"""Expected failures: what a `psr` command reports as one line and exit status 2 instead of a traceback.

An expected failure is the user's input or environment at fault, not the program: a missing or wrong path,
a dataset or checkpoint that is not the needed format, a config that does not match (an unknown preset, a
policy trained for another task, a resumed run with other settings), an output that already exists. The
`psr` entry point (`psr_eval.programs.cli.main`) catches exactly `EXPECTED_ERRORS` around every subcommand,
prints `psr <command>: <message>` on stderr and exits 2; `psr --debug ...` (or `... --debug` after the
subcommand) re-raises, so the traceback shows. Every other exception is a bug and keeps its traceback.

How to hook in (any package; this module sits in the lowest layer so that every layer can import it):

- a module-level error class of your own inherits `ExpectedError` beside its builtin base, e.g.
  `class DatasetError(ExpectedError, ValueError)`, so callers catching `ValueError` keep working;
- a one-off bad input with no class of its own raises `ConfigError(...)` (a `ValueError`);
- the path errors `FileNotFoundError`, `NotADirectoryError`, `IsADirectoryError`, `FileExistsError` and
  `PermissionError` count as expected everywhere: raise them with a message that names the path.

Plain `ValueError`, `KeyError`, `TypeError`, `RuntimeError` ... are not expected: a wrong value deep inside
the model is a bug and must keep its traceback. Raise a marked error where user input is checked.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from typing import TypeVar

T = TypeVar("T")


class ExpectedError(Exception):
    """Marker base: an expected failure caused by the user's input or environment (see the module docstring)."""


class ConfigError(ExpectedError, ValueError):
    """A config, preset or command-line value that is unknown or does not fit the data / model / checkpoint."""


EXPECTED_ERRORS: tuple[type[BaseException], ...] = (
    ExpectedError,
    FileNotFoundError,
    NotADirectoryError,
    IsADirectoryError,
    FileExistsError,
    PermissionError,
)

_MAX_LINE = 600  # characters of a multi-line message shown on the one line


def one_line(err: BaseException) -> str:
    """The error's message on one line: its lines joined by "; ", cut with a pointer to --debug if long."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    if not lines:
        return type(err).__name__
    text = "; ".join(lines)
    if len(text) > _MAX_LINE:
        more = len(lines) - 1
        text = lines[0][:_MAX_LINE] + (f" ... ({more} more lines; --debug shows all)" if more else " ...")
    return text


def lookup(registry: Mapping[str, T], name: str, kind: str) -> T:
    """`registry[name]`, or a ConfigError naming what is available and the closest match (a preset registry's
    one lookup: `lookup(PRESETS, "papr", "training preset")` -> "... 'papr' not found; ... Did you mean 'paper'?")."""
    if name not in registry:
        close = difflib.get_close_matches(name, list(registry), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"{kind} {name!r} not found; available: {sorted(registry)}.{hint}")
    return registry[name]
