"""`rdyn sweep SPEC`: run `rdyn simulate` over a grid of settings, one results folder per cell.

Every cell's argv is checked (:mod:`app.experiments.sweep_spec`) before anything runs; each
cell then runs in-process through ``simulate(args)`` into ``OUT/<cell name>``, where
``cell.json`` records its argv so that a rerun skips finished cells and refuses a folder that
holds results of other settings. docs/experiments/README.md, "Sweeps".
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
from pathlib import Path

from app.experiments.sweep_spec import (
    CELL_FILE,
    SWEEP_FILE,
    Cell,
    RefusingParser,
    SpecError,
    Sweep,
    cell_status,
    load_sweep,
    long_options,
)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sweep`` subcommand."""
    p = sub.add_parser("sweep", help="run `rdyn simulate` over a grid of settings (TOML/YAML)")
    p.add_argument("spec", type=Path, help="the sweep spec (.toml, .yaml or .yml)")
    p.add_argument(
        "--out", type=Path, metavar="DIR", help="the sweep's folder (default: the spec's out)"
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="passed to every cell's rdyn simulate (processes per cell)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDR",
        help="passed to every cell's rdyn simulate (a Dask scheduler)",
    )
    p.add_argument(
        "--scheduler-timeout",
        type=float,
        metavar="SECONDS",
        help="passed to every cell's rdyn simulate (how long to try connecting)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="list the cells and which are finished; run nothing"
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="clear and rerun the cells whose folder holds results of other settings (cells "
        "finished with their current settings are still kept)",
    )
    p.add_argument("--quiet", action="store_true", help="only the sweep's own lines")
    p.set_defaults(func=run)


def simulate_parser() -> argparse.ArgumentParser:
    """The `rdyn simulate` parser as `register` builds it, raising :class:`SpecError`."""
    from app.experiments import cli as experiments_cli

    root = argparse.ArgumentParser(prog="rdyn")
    sub = root.add_subparsers(dest="command", parser_class=RefusingParser)
    experiments_cli.register(sub)
    return sub.choices["simulate"]


def _changed_error(sweep: Sweep, folder: Path, cell: Cell) -> SpecError:
    try:
        old = json.loads((folder / CELL_FILE).read_text()).get("argv", [])
    except (OSError, ValueError, AttributeError):
        old = None
    if old is None:
        what = "files that rdyn sweep did not write"
    else:
        gone = [a for a in old if a not in cell.argv]
        new = [a for a in cell.argv if a not in old]
        what = f"results of other settings ({' '.join(gone) or 'none'} → {' '.join(new) or 'none'})"
    return SpecError(
        f"{sweep.path}: cell {cell.name}: its folder {folder} holds {what}; rerun with --fresh "
        "to discard them, or give another --out"
    )


def run(args: argparse.Namespace) -> int:
    """Check the spec, then run every cell that is not finished (``rdyn sweep``)."""
    parser = simulate_parser()
    try:
        sweep = load_sweep(args.spec, parser)
        runtime = _runtime_argv(args, parser)
    except SpecError as exc:
        raise SystemExit(str(exc)) from None
    except KeyboardInterrupt:
        return 130
    out = args.out if args.out is not None else sweep.out
    if out is None:
        raise SystemExit(f'{args.spec}: no out: give out = "FOLDER" in the spec or --out')
    status = {c.name: cell_status(out / c.name, c.argv) for c in sweep.cells}
    if args.dry_run:
        print(_listing(sweep, out, status))
        return 0
    changed = [c for c in sweep.cells if status[c.name] == "changed"]
    if changed and not args.fresh:
        raise SystemExit(str(_changed_error(sweep, out / changed[0].name, changed[0])))
    out.mkdir(parents=True, exist_ok=True)
    record = json.dumps(sweep.record(), indent=2) + "\n"
    if not (out / SWEEP_FILE).is_file() or (out / SWEEP_FILE).read_text() != record:
        (out / SWEEP_FILE).write_text(record)  # a rerun of the same spec rewrites nothing
    return _run_cells(sweep, out, status, runtime, parser, args.quiet)


def _run_cells(
    sweep: Sweep,
    out: Path,
    status: dict[str, str],
    runtime: list[str],
    parser: argparse.ArgumentParser,
    quiet: bool,
) -> int:
    """Run the cells that are not finished, one after another; 130 on Ctrl-C."""
    todo = [c for c in sweep.cells if status[c.name] != "finished"]
    if len(todo) < len(sweep.cells):
        print(f"skipped {len(sweep.cells) - len(todo)} finished cells")
    for n, cell in enumerate(todo, 1):
        folder = out / cell.name
        try:
            print(f"cell {n}/{len(todo)}: {cell.name}", flush=True)
            if status[cell.name] == "changed":  # --fresh
                shutil.rmtree(folder)
            code = _run_cell(sweep, cell, folder, runtime, parser, quiet)
        except KeyboardInterrupt:
            code = 130
        if code == 130:
            done = len(sweep.cells) - len(todo) + n - 1
            print(
                f"\ninterrupted: {done} of {len(sweep.cells)} cells finished in {out}; cell "
                f"{cell.name} is unfinished (rerun the same command to continue)",
                file=sys.stderr,
            )
            return 130
    print(f"sweep finished: {len(sweep.cells)} cells in {out} (rdyn summarize {out})")
    return 0


def _runtime_argv(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[str]:
    """--workers, --scheduler, --scheduler-timeout and --quiet for every cell, where this
    simulate knows them."""
    options = long_options(parser)
    argv = ["--quiet"] if args.quiet else []
    for name in ("workers", "scheduler", "scheduler-timeout"):
        value = getattr(args, name.replace("-", "_"))
        if value is None:
            continue
        if name not in options:
            raise SpecError(f"--{name}: this rdyn simulate has no --{name} option")
        argv.append(f"--{name}={value}")
    return argv


def _run_cell(
    sweep: Sweep,
    cell: Cell,
    folder: Path,
    runtime: list[str],
    parser: argparse.ArgumentParser,
    quiet: bool,
) -> int:
    """Run one cell's simulate in-process; 130 if interrupted (Ctrl-C)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / CELL_FILE).write_text(json.dumps({"argv": cell.argv, "values": cell.values}) + "\n")
    try:
        args = parser.parse_args([*cell.argv, f"--out={folder}", *runtime])
        with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
            code = int(args.func(args) or 0)
    except SpecError as exc:  # a runtime option the simulate parser refuses
        raise SystemExit(f"{sweep.path}: cell {cell.name}: {exc}") from None
    except SystemExit as exc:
        if exc.code == 130:
            return 130
        raise SystemExit(f"{sweep.path}: cell {cell.name}: {exc.code}") from None
    except Exception as exc:  # a failure inside simulate: its traceback follows
        if _from_interrupt(exc):  # Ctrl-C that a library turned into its own error
            return 130
        print(f"{sweep.path}: cell {cell.name} failed:", file=sys.stderr)
        raise
    if code not in (0, 130):
        raise SystemExit(f"{sweep.path}: cell {cell.name}: rdyn simulate exited with {code}")
    return code


def _from_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while handling a KeyboardInterrupt (or because of one)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt):
            return True
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return False


def _listing(sweep: Sweep, out: Path, status: dict[str, str]) -> str:
    """The --dry-run table: every cell, its status and its argv."""
    counts = {s: list(status.values()).count(s) for s in dict.fromkeys(status.values())}
    lines = [
        f"{len(sweep.cells)} cells in {out}: " + ", ".join(f"{n} {s}" for s, n in counts.items()),
        "",
    ]
    for cell in sweep.cells:
        lines.append(f"{status[cell.name]:>10}  {cell.name}  {' '.join(cell.argv)}")
    return "\n".join(lines)
