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
    out = {}
    for it, vals in sorted(groups.items()):
        n = len(vals)
        mean = sum(vals) / n
        var = sum((v - mean) ** 2 for v in vals) / (n - 1) if n > 1 else 0.0
        out[it] = (mean, math.sqrt(var / n), n)
    return out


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


def summary_table(runs: dict[str, Sequence[dict]], checkpoints: Sequence[int]) -> str:
    """A Markdown table: one row per run and parameter, mean r ± SE at each checkpoint."""
    head = "| run | r of | " + " | ".join(f"{c} queries" for c in checkpoints) + " |"
    lines = [head, "|" + "---|" * (len(checkpoints) + 2)]
    for name, rows in runs.items():
        for col in r_columns(rows):
            stats = mean_se_by_iteration(rows, col)
            cells = [
                f"{stats[c][0]:.2f} ± {stats[c][1]:.2f}" if c in stats else "–" for c in checkpoints
            ]
            lines.append(f"| {name} | {col[2:]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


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
