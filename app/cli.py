"""The `rdyn` command line: experiments and tools around the learning core and the worlds."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(prog="rdyn", description="Reward Dynamics Lab tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    from app.experiments import cli as experiments_cli

    experiments_cli.register(sub)
    from app.experiments import sweep  # above simulate: it runs simulate through its parser

    sweep.register(sub)
    from app.driving import cli as driving_cli

    driving_cli.register(sub)
    from app.worlds import cli as worlds_cli  # after build-queries: adds its --world

    worlds_cli.register(sub)
    from app.reports import cli as reports_cli

    reports_cli.register(sub)
    from app.imported import cli as imported_cli

    imported_cli.register(sub)
    try:
        from app.web import cli as web_cli
    except ImportError:  # the study server is being built (issue 4)
        web_cli = None
    if web_cli is not None:
        web_cli.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `rdyn` command line and return its exit code."""
    from app.worlds.cli import route_build_queries

    argv = list(sys.argv[1:] if argv is None else argv)
    routed = route_build_queries(argv)  # `build-queries --world NAME` of another world
    if routed is not None:
        return routed
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
