"""Tidy CSV files, summary tables and plots of simulation experiments."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def write_csv(path: Path, rows: Sequence[dict], extra: dict) -> None:
    """Write ``rows`` (each merged with the constant columns ``extra``) as a tidy CSV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fields = list(extra) + [k for k in rows[0] if k not in extra]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({**extra, **row})


def read_csv(path: Path) -> list[dict]:
    """Rows of a results CSV with numbers parsed."""
    with Path(path).open(newline="") as fh:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _number(value: str) -> float | int | str:
    try:
        f = float(value)
    except ValueError:
        return value
    return int(f) if f.is_integer() and "." not in value and "e" not in value else f


def r_columns(rows: Sequence[dict]) -> list[str]:
    """The r_* columns of a results table, in order."""
    return [k for k in rows[0] if k.startswith("r_")]


def mean_se_by_iteration(rows: Iterable[dict], column: str) -> dict[int, tuple[float, float, int]]:
    """Mean, standard error and count of ``column`` across truths, per iteration."""
    groups: dict[int, list[float]] = defaultdict(list)
    for row in rows:
        groups[int(row["iteration"])].append(float(row[column]))
    return {it: (*mean_se(vals), len(vals)) for it, vals in sorted(groups.items())}


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """The mean of ``values`` and its standard error (0 for a single value)."""
    n = len(values)
    mean = sum(values) / n
    var = sum((v - mean) ** 2 for v in values) / (n - 1) if n > 1 else 0.0
    return mean, math.sqrt(var / n)


def plot_r(rows: Sequence[dict], path: Path, title: str) -> None:
    """Mean r ± standard error against iterations, one line per parameter (cf. Figs. 2-4)."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    for col in r_columns(rows):
        stats = mean_se_by_iteration(rows, col)
        its = list(stats)
        mean = [stats[i][0] for i in its]
        se = [stats[i][1] for i in its]
        ax.plot(its, mean, label=col[2:])
        ax.fill_between(
            its,
            [m - s for m, s in zip(mean, se, strict=True)],
            [m + s for m, s in zip(mean, se, strict=True)],
            alpha=0.2,
        )
    ax.set_xlabel("number of queries")
    ax.set_ylabel("mean r (eq. 12)")
    ax.set_ylim(-0.4, 1.0)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def worst_by_iteration(rows: Iterable[dict], column: str) -> dict[int, tuple[float, int]]:
    """The lowest value of ``column`` across truths and that truth's index, per iteration."""
    worst: dict[int, tuple[float, int]] = {}
    for row in rows:
        it, value = int(row["iteration"]), float(row[column])
        if it not in worst or value < worst[it][0]:
            worst[it] = (value, int(row["truth"]))
    return dict(sorted(worst.items()))


def summary_table(runs: dict[str, Sequence[dict]], checkpoints: Sequence[int]) -> str:
    """A Markdown table: one row per run and parameter; at each checkpoint the mean r ± its
    standard error across truths and, in brackets, the worst truth's r and index."""
    head = "| run | r of | truths | " + " | ".join(f"{c} queries" for c in checkpoints) + " |"
    lines = [
        "mean r ± SE across truths (worst truth: r, #index)",
        "",
        head,
        "|" + "---|" * (len(checkpoints) + 3),
    ]
    for name, rows in runs.items():
        for col in r_columns(rows):
            cells, n = checkpoint_cells(rows, col, checkpoints)
            lines.append(f"| {name} | {col[2:]} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def checkpoint_cells(
    rows: Sequence[dict], column: str, checkpoints: Sequence[int]
) -> tuple[list[str], int]:
    """The table cells of ``column`` at each checkpoint, ``mean ± SE (worst r, #index)`` or
    "–" where the run has no such iteration, and the number of truths."""
    stats = mean_se_by_iteration(rows, column)
    worst = worst_by_iteration(rows, column)
    cells = [
        f"{stats[c][0]:.2f} ± {stats[c][1]:.2f} ({worst[c][0]:.2f}, #{worst[c][1]})"
        if c in stats
        else "–"
        for c in checkpoints
    ]
    return cells, max((v[2] for v in stats.values()), default=0)


def lead_table(
    runs: dict[str, Sequence[dict]],
    baseline: tuple[str, Sequence[dict]],
    checkpoints: Sequence[int],
) -> str:
    """A Markdown table of each run's lead over ``baseline`` (name, rows), paired by truth:
    at each checkpoint the mean of r(run) − r(baseline) over the truths both have there, its
    paired standard error and, in brackets, how many truths the run is ahead on.

    Pairing by truth index is only meaningful for runs on the same truths; the caller checks.
    """
    base_name, base_rows = baseline
    base = {(int(r["truth"]), int(r["iteration"])): r for r in base_rows}
    head = "| run | r of | pairs | " + " | ".join(f"{c} queries" for c in checkpoints) + " |"
    lines = [
        f"lead over {base_name}, paired by truth: mean r(run) − r({base_name}) ± paired SE "
        "(truths ahead / pairs)",
        "",
        head,
        "|" + "---|" * (len(checkpoints) + 3),
    ]
    for name, rows in runs.items():
        shared = [c for c in r_columns(rows) if c in base_rows[0]]
        for col in shared:
            cells, pairs = [], 0
            for c in checkpoints:
                diffs = [
                    float(r[col]) - float(base[(int(r["truth"]), c)][col])
                    for r in rows
                    if int(r["iteration"]) == c and (int(r["truth"]), c) in base
                ]
                if not diffs:
                    cells.append("–")
                    continue
                pairs = max(pairs, len(diffs))
                mean, se = mean_se(diffs)
                ahead = sum(d > 0 for d in diffs)
                cells.append(f"{mean:+.2f} ± {se:.2f} ({ahead}/{len(diffs)})")
            lines.append(f"| {name} | {col[2:]} | {pairs} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def wall_times(rows: Sequence[dict]) -> dict[str, float | int | str]:
    """Wall time of one run: truths, total seconds, seconds per truth and per query.

    From ``elapsed_seconds`` (the wall time since each truth started) when the CSV has it,
    else the sum of ``select_seconds`` and ``update_seconds`` (older CSVs; a lower bound).
    """
    last: dict[int, float] = {}
    queries: dict[int, int] = defaultdict(int)
    source = "elapsed" if "elapsed_seconds" in rows[0] else "select + update"
    for row in rows:
        t = int(row["truth"])
        if int(row["iteration"]) > 0:
            queries[t] += 1
        if source == "elapsed":
            last[t] = max(last.get(t, 0.0), float(row["elapsed_seconds"]))
        else:
            last[t] = last.get(t, 0.0) + float(row["select_seconds"]) + float(row["update_seconds"])
    total, n_queries = sum(last.values()), sum(queries.values())
    return {
        "truths": len(last),
        "seconds": total,
        "per_truth": total / max(len(last), 1),
        "per_query": total / max(n_queries, 1),
        "source": source,
    }


def wall_time_table(runs: dict[str, Sequence[dict]]) -> str:
    """A Markdown table of every run's wall time (see :func:`wall_times`)."""
    lines = [
        "| run | truths | wall time | per truth | per query | from |",
        "|---|---|---|---|---|---|",
    ]
    for name, rows in runs.items():
        t = wall_times(rows)
        lines.append(
            f"| {name} | {t['truths']} | {t['seconds']:.0f} s | {t['per_truth']:.1f} s | "
            f"{t['per_query']:.2f} s | {t['source']} |"
        )
    return "\n".join(lines)


def plot_truth_curves(
    runs: dict[str, Sequence[dict]], path: Path, title: str, ylabel: str = "r (eq. 12)"
) -> None:
    """Per-truth r curves so the spread shows: one panel per run and parameter, a thin line per
    truth and the mean in bold; ``ylabel`` names what r is (e.g. r up to naming)."""
    names = list(runs)
    cols = r_columns(runs[names[0]])
    fig, axes = plt.subplots(
        len(names),
        len(cols),
        figsize=(3.6 * len(cols), 2.8 * len(names)),
        dpi=110,
        sharex=True,
        sharey=True,
        squeeze=False,
    )
    for row_axes, name in zip(axes, names, strict=True):
        rows = runs[name]
        for ax, col in zip(row_axes, cols, strict=True):
            curves: dict[int, list[tuple[int, float]]] = defaultdict(list)
            for row in rows:
                curves[int(row["truth"])].append((int(row["iteration"]), float(row[col])))
            for points in curves.values():
                points.sort()
                ax.plot(*zip(*points, strict=True), color="tab:blue", lw=0.6, alpha=0.45)
            stats = mean_se_by_iteration(rows, col)
            ax.plot(list(stats), [v[0] for v in stats.values()], color="black", lw=2.2)
            ax.set_title(f"{name}: r({col[2:]})", fontsize=8)
            ax.grid(alpha=0.3)
        row_axes[0].set_ylabel(ylabel)
    for ax in axes[-1]:
        ax.set_xlabel("number of queries")
    axes[0][0].set_ylim(-1.0, 1.0)
    fig.suptitle(title or "per-truth r (thin) and mean (bold)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def plot_comparison(runs: dict[str, Sequence[dict]], path: Path, title: str) -> None:
    """One panel per parameter, one line per run: mean r ± SE against iterations."""
    cols = r_columns(next(iter(runs.values())))
    fig, axes = plt.subplots(1, len(cols), figsize=(4.2 * len(cols), 3.6), dpi=110, sharey=True)
    axes = [axes] if len(cols) == 1 else list(axes)
    for ax, col in zip(axes, cols, strict=True):
        for name, rows in runs.items():
            stats = mean_se_by_iteration(rows, col)
            its = list(stats)
            mean = [stats[i][0] for i in its]
            se = [stats[i][1] for i in its]
            ax.plot(its, mean, label=name)
            ax.fill_between(
                its,
                [m - s for m, s in zip(mean, se, strict=True)],
                [m + s for m, s in zip(mean, se, strict=True)],
                alpha=0.15,
            )
        ax.set_title(f"r({col[2:]})")
        ax.set_xlabel("number of queries")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean r (eq. 12)")
    axes[0].set_ylim(-0.4, 1.0)
    axes[-1].legend(loc="lower right", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
