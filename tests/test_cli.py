"""The console entry point wires every registered subcommand."""

from psr_eval.programs import cli


def test_parser_builds():
    parser = cli.build_parser()
    assert parser.prog == "psr"
