"""The argparse types every `psr` subcommand shares (psr_jax.cli_types) and the preset registries' one lookup
(openpi_bridge.errors.lookup)."""

from __future__ import annotations

import argparse
import math

import pytest

from openpi_bridge.errors import ConfigError, lookup
from psr_jax.cli_types import nonnegative_float, nonnegative_int, positive_float, positive_int


def test_integer_types_accept_their_range_and_name_the_bad_value():
    assert positive_int("1") == 1 and nonnegative_int("0") == 0
    with pytest.raises(argparse.ArgumentTypeError, match="expected a positive integer, got 0"):
        positive_int("0")
    with pytest.raises(argparse.ArgumentTypeError, match="expected an integer >= 0, got -1"):
        nonnegative_int("-1")


def test_float_types_accept_their_range_and_refuse_nan_and_inf():
    assert positive_float("0.5") == 0.5 and nonnegative_float("0") == 0.0
    with pytest.raises(argparse.ArgumentTypeError, match="must be > 0, got 0"):
        positive_float("0")
    for bad in ("-0.1", "inf", "nan"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a finite number >= 0"):
            nonnegative_float(bad)
    with pytest.raises(argparse.ArgumentTypeError, match="expected a number >= 0, got 'x'"):
        nonnegative_float("x")
    assert not math.isnan(nonnegative_float("1e3"))


def test_lookup_returns_the_entry_or_names_the_closest():
    registry = {"paper": 1, "tiny": 2}
    assert lookup(registry, "tiny", "preset") == 2
    with pytest.raises(ConfigError, match=r"^preset 'papr' not found; available: \['paper', 'tiny'\]\. "
                                          r"Did you mean 'paper'\?$"):
        lookup(registry, "papr", "preset")
    with pytest.raises(ConfigError, match=r"not found; available: \['paper', 'tiny'\]\.$"):
        lookup(registry, "zzzzzz", "preset")
