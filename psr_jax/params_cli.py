"""`psr params --preset NAME [--json]`: parameter counts per component, from shape evaluation only.

Each preset maps to a function returning `{group name: abstract parameter subtree}` (leaves are
`jax.ShapeDtypeStruct`s from `jax.eval_shape`, so nothing is allocated, even for the 3.4 B-parameter
pi0.5). Adding a preset (e.g. `paper`, with groups `psr_encoder`, `psr_decoder`, `psr_injection` next
to pi0.5's) is one entry in `PRESETS`.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax

from openpi_bridge.config import pi05_preset
from openpi_bridge.errors import ConfigError
from openpi_bridge.pi05 import Pi05, param_groups

GroupFn = Callable[[], dict[str, Any]]


def _pi05_groups(preset: str) -> GroupFn:
    def groups() -> dict[str, Any]:
        return param_groups(Pi05(pi05_preset(preset)).abstract_params())

    return groups


def _psr_vla_groups(preset: str) -> GroupFn:
    """pi0.5's groups followed by the PSR parts `psr_encoder`, `psr_injection`, `psr_decoder`."""

    def groups() -> dict[str, Any]:
        from psr_jax.psr_vla import PSRVLA, vla_preset  # lazy: only PSR presets need the PSR model

        params = PSRVLA(vla_preset(preset)).abstract_params()
        pi05 = {k: v for k, v in params.items() if not k.startswith("psr_")}
        return {**param_groups(pi05), **{k: params[k] for k in ("psr_encoder", "psr_injection", "psr_decoder")}}

    return groups


PRESETS: Mapping[str, GroupFn] = {
    "pi05_base": _pi05_groups("pi05_base"),
    "pi05_mid": _pi05_groups("pi05_mid"),
    "pi05_dummy": _pi05_groups("pi05_dummy"),
    # PSR-VLA presets (psr_jax/psr_vla.py); `paper` = pi0.5 base + the paper-sized PSR encoder.
    "paper": _psr_vla_groups("paper"),
    "psr_vla_mid": _psr_vla_groups("mid"),
    "psr_vla_dummy": _psr_vla_groups("dummy"),
}


def count(tree: Any) -> int:
    """Number of scalars in a tree of arrays or shape structs."""
    return sum(math.prod(leaf.shape) for leaf in jax.tree.leaves(tree))


def group_counts(preset: str) -> dict[str, int]:
    if preset not in PRESETS:
        close = difflib.get_close_matches(preset, list(PRESETS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"Unknown preset {preset!r}; known: {sorted(PRESETS)}.{hint}")
    return {name: count(tree) for name, tree in PRESETS[preset]().items()}


def _main(args: argparse.Namespace) -> int:
    counts = group_counts(args.preset)
    total = sum(counts.values())
    width = max(len(n) for n in [*counts, "total"])
    print(f"parameters of preset {args.preset!r} (shape evaluation only)")
    for name, n in counts.items():
        print(f"  {name:<{width}}  {n:>15,}  {n / total:7.2%}")
    print(f"  {'total':<{width}}  {total:>15,}")
    if "psr_decoder" in counts:
        # The decoder is training-only (Stage 1); the served policy is everything else.
        print(f"  {'served policy (total - psr_decoder)'}  {total - counts['psr_decoder']:>15,}")
    if args.json:
        print(json.dumps({"groups": counts, "total": total}))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("params", help="parameter counts per component of a preset (no allocation)")
    parser.add_argument("--preset", default="pi05_base", help=f"one of {sorted(PRESETS)} (default pi05_base)")
    parser.add_argument("--json", action="store_true", help='also print {"groups": {name: count}, "total": N} last')
    parser.set_defaults(func=_main)
