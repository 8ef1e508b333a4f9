"""Where the stopping rule would have stopped a fixed-length run, for many thresholds at once
(docs/experiments/stopping.md; not a test).

A run with the rule is the same run without it cut where the rule first holds (same random
streams: ``tests/core/test_stopping.py``), so one ``rdyn simulate`` run of Q fixed queries gives
every threshold's result: after ``it`` answers the rule looks at that row's ``alpha_sd_max`` and
at the score of the query selected next (row ``it + 1``'s ``score``), as
:class:`app.core.stopping.StoppingRule` does. Prints, per rule, the mean queries used, mean r at
the stop (as reported, ``r_*``; up to naming, ``rn_*``) against r at Q fixed queries (paired
difference ± SE), and the worst truth; ``--ceiling`` adds a stop that knows the truth.

    python scripts/stopping_sweep.py RESULTS.csv [--min-queries 10] \
        [--information 0.3,0.2] [--alpha-sd 1.0,0.8]
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.core.stopping import StoppingRule  # noqa: E402
from app.experiments.report import read_csv  # noqa: E402


def stop_iteration(rows: list[dict], rule: StoppingRule) -> int:
    """The iteration (answers) a truth's run stops at under ``rule`` (rows: 0..Q in order)."""
    last = rows[-1]["iteration"]
    for it in range(last):
        if rule.alpha_reason(it, float(rows[it]["alpha_sd_max"])) is not None:
            return it
        if rule.information_reason(it, float(rows[it + 1]["score"])) is not None:
            return it
    return last


def mean_se(values: list[float]) -> tuple[float, float]:
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0


def truth_stop(rows: list[dict], tol: float) -> int:
    """The first iteration at which r up to naming of w1 and α1 is within ``tol`` of its value
    at the run's end (a stop that knows the truth: no rule can stop sooner at equal r)."""
    w, a = rows[-1]["rn_w1"], rows[-1]["rn_alpha1"]
    return next(r["iteration"] for r in rows if r["rn_w1"] >= w - tol and r["rn_alpha1"] >= a - tol)


def sweep(
    path: Path, rules: list[StoppingRule], columns: list[str], ceilings: list[float] = ()
) -> str:
    by_truth: dict[int, list[dict]] = defaultdict(list)
    for row in read_csv(path):
        by_truth[int(row["truth"])].append(row)
    runs = [sorted(rows, key=lambda r: r["iteration"]) for _, rows in sorted(by_truth.items())]
    head = "| rule | queries used | " + " | ".join(
        f"{c} at stop (vs fixed: Δ ± SE; worst)" for c in columns
    )
    lines = [head + " |", "|---|---|" + "---|" * len(columns)]
    fixed_q = runs[0][-1]["iteration"]
    for rule in rules:
        stops = [stop_iteration(rows, rule) for rows in runs]
        used = mean_se(stops)
        cells = []
        for c in columns:
            at = [rows[s][c] for rows, s in zip(runs, stops, strict=True)]
            fixed = [rows[-1][c] for rows in runs]
            m, _ = mean_se(at)
            d, se = mean_se(list(np.subtract(at, fixed)))
            worst = int(np.argmin(at))
            cells.append(f"{m:.2f} ({d:+.2f} ± {se:.2f}; {at[worst]:.2f} #{worst})")
        name = f"info < {rule.information:g}, α sd < {rule.alpha_sd:g}, min {rule.min_queries}"
        lines.append(f"| {name} | {used[0]:.1f} ± {used[1]:.1f} | " + " | ".join(cells) + " |")
    for tol in ceilings:  # a stop that knows the truth: the ceiling of any stopping rule
        stops = [truth_stop(rows, tol) for rows in runs]
        used = mean_se(stops)
        name = f"knows the truth: first rn_w1, rn_alpha1 ≥ final − {tol:g}"
        lines.append(
            f"| {name} | {used[0]:.1f} ± {used[1]:.1f} | "
            + " | ".join(
                f"{mean_se([rows[s][c] for rows, s in zip(runs, stops, strict=True)])[0]:.2f}"
                for c in columns
            )
            + " |"
        )
    fixed_cells = [f"{mean_se([rows[-1][c] for rows in runs])[0]:.2f}" for c in columns]
    lines.append(f"| {fixed_q} fixed | {fixed_q} | " + " | ".join(fixed_cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", type=Path)
    p.add_argument("--min-queries", default="10", help="comma-separated minimums")
    p.add_argument("--information", default="0", help="comma-separated thresholds (nats)")
    p.add_argument("--alpha-sd", default="0", help="comma-separated thresholds")
    p.add_argument("--columns", default="r_w1,r_w2,r_alpha1,rn_w1,rn_w2,rn_alpha1")
    p.add_argument(
        "--ceiling",
        default="",
        help="comma-separated tolerances: rows for a stop that knows the truth (the first "
        "iteration whose rn_w1 and rn_alpha1 are within TOL of the final ones)",
    )
    args = p.parse_args(argv)
    rules = [
        StoppingRule(float(i), float(a), int(m))
        for m in args.min_queries.split(",")
        for i in args.information.split(",")
        for a in args.alpha_sd.split(",")
        if float(i) > 0 or float(a) > 0
    ]
    ceilings = [float(t) for t in args.ceiling.split(",") if t.strip()]
    print(sweep(args.results, rules, args.columns.split(","), ceilings))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
