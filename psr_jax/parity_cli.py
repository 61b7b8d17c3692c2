"""`psr parity FIXTURE_DIR [--model pi05|psr_vla] [--json FILE]`: parity checks on an openpi fixture.

`--model pi05` (default) recomputes every pi0.5 output of the fixture (`openpi_bridge.parity`);
`--model psr_vla` checks that a fresh PSR-VLA on the fixture's weights equals pi0.5 and moves once its
injections are perturbed (`psr_jax.vla_parity`). The command is registered here, above both: the
bridge package is pi0.5-only and imports nothing from psr_jax.
"""

from __future__ import annotations

import argparse

from openpi_bridge import parity


def _main(args: argparse.Namespace) -> int:
    if args.model == "psr_vla":
        from psr_jax.vla_parity import run_vla_parity  # lazy: pi0.5 parity needs no PSR model

        return parity.write_report(run_vla_parity(args.fixture_dir), args.json)
    return parity.write_report(parity.run_parity(args.fixture_dir), args.json)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("parity", help=parity.PARITY_HELP, description=parity.__doc__.split("\n\n")[0])
    parity.add_arguments(parser)
    parser.add_argument(
        "--model",
        choices=("pi05", "psr_vla"),
        default="pi05",
        help="pi05: every pi0.5 output; psr_vla: a fresh PSR-VLA on these weights equals pi0.5, and moves when its injections do",
    )
    parser.set_defaults(func=_main)
