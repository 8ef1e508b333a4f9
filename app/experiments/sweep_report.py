"""`rdyn summarize DIR` on a sweep folder: one table, summary.csv and one figure across the grid.

A sweep folder (``rdyn sweep``) holds ``sweep.json``: its grid keys and cells. The summary has a
row per finished cell and r_* parameter (the grid values as columns, then mean r ± SE and the
worst truth at each checkpoint, as `rdyn summarize` prints for runs); unfinished cells are
listed as such. docs/experiments/README.md, "Sweeps".
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path

from app.experiments import report
from app.experiments.sweep_spec import SWEEP_FILE, cell_status

_STYLES = ("-", "--", ":", "-.")


def is_sweep(path: Path) -> bool:
    """True for a folder written by ``rdyn sweep`` (it holds sweep.json)."""
    return path.is_dir() and (path / SWEEP_FILE).is_file()


def read_record(folder: Path) -> dict:
    """The sweep's ``sweep.json``: its grid keys and cells (name, values, argv)."""
    try:
        record = json.loads((folder / SWEEP_FILE).read_text())
        keys, grid, cells = record["keys"], record["grid"], record["cells"]
        good = all(k in grid for k in keys) and all(
            {"name", "values", "argv"} <= set(c) and all(k in c["values"] for k in keys)
            for c in cells
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SystemExit(f"{folder / SWEEP_FILE}: not a sweep record ({exc})") from None
    if not good:
        raise SystemExit(f"{folder / SWEEP_FILE}: not a sweep record (cells without grid values)")
    return record


def cell_statuses(folder: Path, record: dict) -> dict[str, str]:
    """Every cell's status (:func:`app.experiments.sweep.cell_status`), in grid order."""
    return {c["name"]: cell_status(folder / c["name"], c["argv"]) for c in record["cells"]}


def expand(paths: Sequence[Path]) -> list[Path]:
    """``paths`` with every sweep folder replaced by its finished cells' folders."""
    out: list[Path] = []
    for path in paths:
        if not is_sweep(path):
            out.append(path)
            continue
        status = cell_statuses(path, read_record(path))
        out += [path / name for name, s in status.items() if s == "finished"]
    return out


def finished_runs(folder: Path) -> tuple[dict, dict[str, list[dict]], dict[str, str]]:
    """The sweep's record, the rows of its finished cells by cell name, and every cell's
    status, in grid order."""
    record = read_record(folder)
    status = cell_statuses(folder, record)
    runs = {
        name: report.read_csv(folder / name / "results.csv")
        for name, s in status.items()
        if s == "finished"
    }
    return record, runs, status


def _columns(runs: dict[str, Sequence[dict]]) -> list[str]:
    """The r_* columns of every run, in the order they first appear (cells may differ in k)."""
    return list(dict.fromkeys(c for rows in runs.values() for c in report.r_columns(rows)))


def _shown(status: str) -> str:
    """A cell's status in the summary: finished, unfinished (not run or not every truth), or
    changed (its folder holds results of other settings)."""
    return "unfinished" if status == "new" else status


def _value(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def grid_table(
    record: dict, runs: dict[str, Sequence[dict]], status: dict[str, str], checkpoints: list[int]
) -> str:
    """A Markdown table: a row per cell and r_* parameter, the grid values first, then mean r ±
    SE across truths (worst truth: r, #index) at each checkpoint; unfinished cells in one row."""
    keys = record["keys"]
    head = [*keys, "r of", "truths", *(f"{c} queries" for c in checkpoints)]
    lines = [
        f"mean r ± SE across truths (worst truth: r, #index); {len(runs)} of "
        f"{len(status)} cells finished",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for cell in record["cells"]:
        values = [_value(cell["values"][k]) for k in keys]
        rows = runs.get(cell["name"])
        if rows is None:
            dashes = ["–"] * len(checkpoints)
            shown = _shown(status[cell["name"]])
            lines.append("| " + " | ".join([*values, shown, "–", *dashes]) + " |")
            continue
        for col in report.r_columns(rows):
            cells, n = report.checkpoint_cells(rows, col, checkpoints)
            lines.append("| " + " | ".join([*values, col[2:], str(n), *cells]) + " |")
    return "\n".join(lines)


def summary_rows(
    record: dict, runs: dict[str, Sequence[dict]], status: dict[str, str], checkpoints: list[int]
) -> list[dict]:
    """One row per cell × checkpoint: the cell, its grid values, its status, the truths there
    and, per r_* column, the mean, SE and worst truth's r (empty where the cell has none)."""
    columns = _columns(runs)
    out = []
    for cell in record["cells"]:
        name = cell["name"]
        rows = runs.get(name, [])
        own = report.r_columns(rows) if rows else []
        stats = {col: report.mean_se_by_iteration(rows, col) for col in own}
        worst = {col: report.worst_by_iteration(rows, col) for col in own}
        for c in checkpoints:
            row: dict = {"cell": name, **{k: _value(cell["values"][k]) for k in record["keys"]}}
            row |= {"status": _shown(status[name]), "queries": c, "truths": ""}
            for col in columns:
                have = col in stats and c in stats[col]
                row["truths"] = stats[col][c][2] if have else row["truths"]
                row[f"{col}_mean"] = stats[col][c][0] if have else ""
                row[f"{col}_se"] = stats[col][c][1] if have else ""
                row[f"{col}_worst"] = worst[col][c][0] if have else ""
            out.append(row)
    return out


def write_summary_csv(path: Path, rows: list[dict]) -> None:
    """Write :func:`summary_rows` as a CSV (the union of the columns, in first-seen order)."""
    fields = list(dict.fromkeys(k for row in rows for k in row))
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(rows)


def _styles(record: dict, names: list[str]) -> dict[str, tuple[str, str, str]]:
    """A (label, colour, line style) per cell: the label holds the grid keys that vary; with two
    or more such keys the last (often the seed) sets the line style, the others the colour."""
    import matplotlib.pyplot as plt

    cells = {c["name"]: c for c in record["cells"] if c["name"] in names}
    varying = [k for k in record["keys"] if len(record["grid"][k]) > 1] or record["keys"][:1]
    dashed = varying[-1] if len(varying) > 1 and len(record["grid"][varying[-1]]) <= 4 else None
    coloured = [k for k in varying if k != dashed]
    shades = sorted({tuple(_value(cells[n]["values"][k]) for k in coloured) for n in names})
    shades = sorted(shades, key=lambda s: _grid_index(record, coloured, s))
    cmap = plt.get_cmap("tab10" if len(shades) <= 10 else "tab20")
    out = {}
    for n in names:
        values = cells[n]["values"]
        shade = tuple(_value(values[k]) for k in coloured)
        style = _STYLES[record["grid"][dashed].index(values[dashed])] if dashed else "-"
        label = ", ".join(f"{k}={_value(values[k])}" for k in varying)
        out[n] = (label, cmap(shades.index(shade) % cmap.N), style)
    return out


def _grid_index(record: dict, keys: list[str], shade: tuple[str, ...]) -> list[int]:
    """A colour's place in grid order."""
    return [
        [_value(v) for v in record["grid"][k]].index(s) for k, s in zip(keys, shade, strict=True)
    ]


def plot_grid(record: dict, runs: dict[str, Sequence[dict]], path: Path, title: str) -> None:
    """Small multiples across the grid: a panel per r_* parameter, a line of mean r per cell
    against the number of queries with its SE band, one legend for all panels."""
    import matplotlib.pyplot as plt

    columns = _columns(runs)
    styles = _styles(record, list(runs))
    ncols = min(len(columns), 3)
    nrows = math.ceil(len(columns) / ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(3.9 * ncols + 3.4, 3.2 * nrows + 0.5), dpi=110, squeeze=False
    )
    flat = [ax for row in axes for ax in row]
    for ax, col in zip(flat, columns, strict=False):
        for name, rows in runs.items():
            if col not in rows[0]:
                continue
            stats = report.mean_se_by_iteration(rows, col)
            its, mean = list(stats), [v[0] for v in stats.values()]
            se = [v[1] for v in stats.values()]
            label, colour, style = styles[name]
            ax.plot(its, mean, color=colour, ls=style, lw=1.6, label=label)
            low = [m - s for m, s in zip(mean, se, strict=True)]
            high = [m + s for m, s in zip(mean, se, strict=True)]
            ax.fill_between(its, low, high, color=colour, alpha=0.1, lw=0)
        ax.set_title(f"r({col[2:]})", fontsize=10)
        ax.set_xlabel("number of queries")
        ax.set_ylim(-0.4, 1.0)
        ax.grid(alpha=0.3)
    for ax in flat[len(columns) :]:
        ax.set_visible(False)
    for row in axes:
        row[0].set_ylabel("mean r (eq. 12)")
    handles = {}
    for ax in flat:
        for line in ax.get_lines():
            handles.setdefault(line.get_label(), line)
    order = [styles[n][0] for n in runs]
    fig.legend(
        [handles[label] for label in order if label in handles],
        [label for label in order if label in handles],
        loc="center left",
        bbox_to_anchor=(1 - 3.3 / (3.9 * ncols + 3.4), 0.5),
        fontsize=8,
        frameon=False,
    )
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1 - 3.4 / (3.9 * ncols + 3.4), 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
