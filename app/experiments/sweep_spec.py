"""Sweep specs: a grid of `rdyn simulate` settings (TOML or YAML), checked into cells.

A spec holds ``out`` (the sweep's folder), ``base`` (options every cell shares) and ``grid``
(lists whose every combination is one cell), each key an `rdyn simulate` option by its long
name. :func:`load_sweep` turns it into cells, each with its folder name and simulate argv,
checked by the simulate parser itself (given by the caller: `rdyn sweep` builds it with
:func:`app.experiments.sweep.simulate_parser`). docs/experiments/README.md, "Sweeps".
"""

from __future__ import annotations

import argparse
import csv
import difflib
import hashlib
import itertools
import json
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import yaml

SWEEP_FILE = "sweep.json"  # in the sweep's folder: the spec as parsed and its cells
CELL_FILE = "cell.json"  # in a cell's folder: the argv its results come from
SPEC_KEYS = ("out", "base", "grid")
# Options of a run rather than of its results: given on the `rdyn sweep` command line, never
# part of a cell's settings (the same cell run with 1 or 4 workers has the same results).
RUNTIME = {
    "out": "give --out to rdyn sweep",
    "quiet": "give --quiet to rdyn sweep",
    "workers": "give --workers to rdyn sweep",
    "scheduler": "give --scheduler to rdyn sweep",
    "scheduler-timeout": "give --scheduler-timeout to rdyn sweep",
    "fresh": "rdyn sweep --fresh reruns the cells whose settings changed",
}
_SAFE = re.compile(r"[^A-Za-z0-9._+-]+")


class SpecError(ValueError):
    """A sweep spec that cannot run: the message names the file, the cell and the key."""


class RefusingParser(argparse.ArgumentParser):
    """An argument parser that raises :class:`SpecError` instead of printing and exiting."""

    def error(self, message: str):  # type: ignore[override]
        raise SpecError(message)


@dataclass(frozen=True)
class Cell:
    """One combination of the grid: its folder name, grid values and simulate argv."""

    name: str
    values: dict[str, object]
    argv: list[str]


@dataclass(frozen=True)
class Sweep:
    """A checked spec: its file, folder (``None`` if the spec names none), base, grid, cells."""

    path: Path
    out: Path | None
    base: dict[str, object]
    grid: dict[str, list]
    cells: list[Cell]

    def record(self) -> dict:
        """What ``sweep.json`` holds."""
        return {
            "spec": str(self.path.resolve()),
            "base": self.base,
            "grid": self.grid,
            "keys": list(self.grid),
            "cells": [{"name": c.name, "values": c.values, "argv": c.argv} for c in self.cells],
        }


def read_spec(path: Path) -> dict:
    """The spec file's mapping: TOML for ``.toml``, YAML for ``.yaml``/``.yml``."""
    kind = {".toml": "TOML", ".yaml": "YAML", ".yml": "YAML"}.get(path.suffix.lower())
    if kind is None:
        raise SpecError(f"{path}: a sweep spec is a .toml, .yaml or .yml file")
    try:
        text = path.read_text()
    except OSError as exc:
        raise SpecError(f"cannot read the sweep spec {path}: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text) if kind == "TOML" else yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise SpecError(f"{path}: not valid {kind}: {exc}") from exc
    if not isinstance(data, dict):
        raise SpecError(f"{path}: expected a mapping with out, base and grid")
    return data


def load_sweep(path: Path, parser: argparse.ArgumentParser) -> Sweep:
    """Read and check a spec: every cell's argv parses with ``parser`` (the simulate parser,
    raising :class:`SpecError`: :func:`app.experiments.sweep.simulate_parser`)."""
    data = read_spec(path)
    unknown = [k for k in data if k not in SPEC_KEYS]
    if unknown:
        raise SpecError(f"{path}: unknown key {unknown[0]!r} (a spec has out, base and grid)")
    out = data.get("out")
    if out is not None and not (isinstance(out, str) and out.strip()):
        raise SpecError(f"{path}: out must be a folder name, got {out!r}")
    base, grid = data.get("base", {}), data.get("grid")
    if not isinstance(base, dict):
        raise SpecError(f"{path}: base must be a table of rdyn simulate options")
    if not isinstance(grid, dict) or not grid:
        raise SpecError(f"{path}: grid must be a non-empty table of lists")
    options = long_options(parser)
    base_argv = []
    for key, value in base.items():
        base_argv += _option_argv(path, "base", key, value, options)
    names: dict[str, str] = {}
    for where, table in (("base", base), ("grid", grid)):
        for key in table:
            if _canonical(key) in names:
                first = names[_canonical(key)]
                raise SpecError(
                    f"{path}: {key!r} is in both base and grid (give it in one of them)"
                    if (first in base) != (where == "base")
                    else f"{path}: {where}: {first!r} and {key!r} are the same option"
                )
            names[_canonical(key)] = key
    labels: dict[str, list[str]] = {}
    for key, values in grid.items():
        labels[key] = _grid_labels(path, key, values, options)
    cells = []
    for combo in itertools.product(*(range(len(v)) for v in grid.values())):
        values = {k: grid[k][i] for k, i in zip(grid, combo, strict=True)}
        name = _cell_name({k: labels[k][i] for k, i in zip(grid, combo, strict=True)})
        argv = list(base_argv)
        for key, value in values.items():
            argv += _option_argv(path, f"cell {name}", key, value, options)
        try:
            parser.parse_args(argv)
        except SpecError as exc:
            raise SpecError(f"{path}: cell {name}: {exc}") from None
        cells.append(Cell(name, values, argv))
    folder = None if out is None else Path(os.path.normpath(path.parent / Path(out).expanduser()))
    return Sweep(path, folder, dict(base), {k: list(v) for k, v in grid.items()}, cells)


def _canonical(key: str) -> str:
    return str(key).replace("_", "-")


def long_options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """The simulate parser's options by long name without ``--``."""
    return {
        s[2:]: action
        for action in parser._actions
        for s in action.option_strings
        if s.startswith("--") and s != "--help"
    }


def _option_argv(
    path: Path, where: str, key: str, value: object, options: dict[str, argparse.Action]
) -> list[str]:
    """``key = value`` of a spec as simulate arguments: ``--key=value``, a flag for a boolean."""
    name = _canonical(key)
    if name in RUNTIME:
        raise SpecError(f"{path}: {where}: {key!r} is not a cell setting ({RUNTIME[name]})")
    action = options.get(name)
    if action is None or name.startswith("no-"):
        close = difflib.get_close_matches(name, list(options), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise SpecError(f"{path}: {where}: unknown option {key!r} (not in rdyn simulate){hint}")
    flag = f"--{name}"
    if action.nargs == 0:  # a flag: store_true or --x/--no-x
        if not isinstance(value, bool):
            raise SpecError(f"{path}: {where}: {key!r} is a flag: true or false, got {value!r}")
        if isinstance(action, argparse.BooleanOptionalAction):
            return [flag if value else f"--no-{name}"]
        return [flag] if value == action.const else []
    if isinstance(value, bool) or not isinstance(value, int | float | str):
        raise SpecError(
            f"{path}: {where}: {key!r} takes one value ({action.metavar or name}), got {value!r}"
            + (" (a list of values goes in grid)" if isinstance(value, list) else "")
        )
    return [f"{flag}={value}"]


def _grid_labels(
    path: Path, key: str, values: object, options: dict[str, argparse.Action]
) -> list[str]:
    """The folder-name label of each value of a grid list, checked to be distinct."""
    if not isinstance(values, list):
        raise SpecError(f"{path}: grid: {key!r} must be a list of values, got {values!r}")
    if not values:
        raise SpecError(f"{path}: grid: {key!r} is an empty list (a grid key needs a value)")
    labels = [_label(v) for v in values]
    for label in labels:
        if labels.count(label) > 1:
            raise SpecError(f"{path}: grid: {key!r} repeats the value {label}")
    _option_argv(path, "grid", key, values[0], options)  # an unknown key is named here
    return labels


def _label(value: object) -> str:
    """A value as it appears in a folder name (characters outside [A-Za-z0-9._+-] replaced,
    with a short hash of the value so that two values never share a folder)."""
    text = str(value).lower() if isinstance(value, bool) else str(value)
    safe = _SAFE.sub("_", text)
    if safe != text or not safe:
        safe += "-" + hashlib.sha1(text.encode()).hexdigest()[:6]
    return safe


def _cell_name(labels: dict[str, str]) -> str:
    """``key=value,key=value`` in grid order, shortened (with a hash) beyond 200 characters."""
    name = ",".join(f"{_canonical(k).replace('-', '_')}={v}" for k, v in labels.items())
    if len(name) > 200:
        name = name[:190] + "-" + hashlib.sha1(name.encode()).hexdigest()[:8]
    return name


def cell_status(folder: Path, argv: list[str]) -> str:
    """``finished`` (every truth's results from this argv), ``unfinished`` (started with this
    argv), ``new`` (no folder, or nothing in it but another argv's cell.json) or ``changed``
    (results of other settings, or files rdyn sweep did not write)."""
    if not folder.is_dir() or not any(folder.iterdir()):
        return "new"
    try:
        recorded = json.loads((folder / CELL_FILE).read_text()).get("argv")
    except (OSError, ValueError, AttributeError):
        recorded = None
    if recorded != argv:  # results of other settings, unless nothing but the cell.json
        return "new" if all(p.name == CELL_FILE for p in folder.iterdir()) else "changed"
    return "finished" if _complete(folder) else "unfinished"


def _complete(folder: Path) -> bool:
    """A run's results with every truth: config.json (without ``finished_truths``, which an
    interrupted `rdyn simulate` writes beside the truths it finished) and results.csv with
    rows of as many truths as config.json counts."""
    try:
        config = json.loads((folder / "config.json").read_text())
        with (folder / "results.csv").open(newline="") as fh:
            truths = {row["truth"] for row in csv.DictReader(fh)}
    except (OSError, ValueError, KeyError, TypeError):
        return False
    n = config.get("truths") if isinstance(config, dict) else None
    return "finished_truths" not in config and n == len(truths) > 0
