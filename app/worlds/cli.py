"""`rdyn worlds` and `rdyn build-queries --world NAME` (issue 30; docs/worlds.md)."""

from __future__ import annotations

import argparse
import importlib
import sys
import textwrap
from collections.abc import Sequence

from app.worlds.base import DEFAULT_WORLD
from app.worlds.registry import BUILT_IN, get_world

IMPORT_COMMAND = "rdyn import-queries SPEC --out DB.npz"


def register(sub: argparse._SubParsersAction) -> None:
    """Register `rdyn worlds`, and `--world` on the driving world's `rdyn build-queries`
    (registered before; :func:`route_build_queries` sends other worlds to their own)."""
    p = sub.add_parser(
        "worlds",
        help="list the worlds (tasks) query databases can be built for",
        description="List every world: its name, title, participant-page renderer, "
        "description, whether it plans rating clips and has attention checks, and how its "
        "query databases are made.",
    )
    p.set_defaults(func=run_worlds)
    build = sub.choices.get("build-queries")
    if build is not None:
        names = ", ".join(BUILT_IN)
        build.add_argument(
            "--world",
            default=DEFAULT_WORLD,
            help=f"the world ({names}; default {DEFAULT_WORLD}: the options here). Another "
            "world's options: rdyn build-queries --world NAME --help",
        )


def _cli_module(name: str):  # noqa: ANN202 - a module or None
    try:
        return importlib.import_module(f"app.{name}.cli")
    except ModuleNotFoundError as exc:
        if exc.name in (f"app.{name}", f"app.{name}.cli"):
            return None  # the world has no command line (or is not installed)
        raise


def how_built(name: str) -> str | None:
    """The command that makes a world's query databases, or None."""
    if name == DEFAULT_WORLD:
        return "rdyn build-queries"
    module = _cli_module(name)
    if module is not None and hasattr(module, "build_queries"):
        return f"rdyn build-queries --world {name}"
    if module is not None and hasattr(module, "import_queries"):
        return IMPORT_COMMAND
    return None


def world_lines(name: str) -> list[str]:
    """The lines `rdyn worlds` prints for one world."""
    try:
        world = get_world(name)
    except ImportError as exc:
        return [f"{name}: not available in this installation ({exc})"]
    planner = "planned per reward" if getattr(world, "has_planner", False) else "the database's"
    checks = "yes" if world.attention_checks else "no"
    return [
        f"{world.name}: {world.title}",
        f"  renderer: {world.renderer}; rating clips: {planner}; attention checks: {checks}",
        textwrap.fill(world.description, 92, initial_indent="  ", subsequent_indent="  "),
        f"  databases: {how_built(name) or '(none: built in Python)'}",
    ]


def run_worlds(args: argparse.Namespace) -> int:  # noqa: ARG001
    """Print every world (`rdyn worlds`); exit code 0."""
    for i, name in enumerate(BUILT_IN):
        if i:
            print()
        for line in world_lines(name):
            print(line)
    print()
    print(f"Your own task: `{IMPORT_COMMAND}` builds a database of the imported")
    print("world from your own files (features per node, trajectories or videos; docs/worlds.md).")
    return 0


def world_option(argv: Sequence[str]) -> tuple[str, list[str]]:
    """The ``--world NAME`` (or ``--world=NAME``) of ``argv`` and ``argv`` without it; the
    default world when there is none."""
    rest, world, i = [], DEFAULT_WORLD, 0
    argv = list(argv)
    while i < len(argv):
        arg = argv[i]
        if arg == "--world" and i + 1 < len(argv):
            world, i = argv[i + 1], i + 2
            continue
        if arg.startswith("--world="):
            world = arg.split("=", 1)[1]
        else:
            rest.append(arg)
        i += 1
    return world, rest


def route_build_queries(argv: Sequence[str]) -> int | None:
    """`rdyn build-queries --world NAME ...` for NAME other than driving: run
    ``app.<NAME>.cli.build_queries(rest)`` and return its exit code; None for driving (the
    command parses as before). An unknown world, or one without the command: one error line,
    exit code 2."""
    if list(argv[:1]) != ["build-queries"]:
        return None
    name, rest = world_option(argv[1:])
    if name == DEFAULT_WORLD:
        return None
    if name not in BUILT_IN:
        known = ", ".join(BUILT_IN)
        print(f"rdyn build-queries: error: unknown world {name!r}; the worlds are: {known}",
              file=sys.stderr)  # fmt: skip
        return 2
    module = _cli_module(name)
    if module is None or not hasattr(module, "build_queries"):
        how = how_built(name) if module is not None else None
        hint = f"; its databases are made with `{how}`" if how else f" (app.{name}.cli)"
        print(f"rdyn build-queries: error: the {name} world has no build-queries{hint}",
              file=sys.stderr)  # fmt: skip
        return 2
    return int(module.build_queries(rest) or 0)
