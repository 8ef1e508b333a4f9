"""Pool ``rdyn simulate`` runs (or ``scripts/ceiling_selector.py`` CSVs) of several seeds into one
table per configuration: mean ± SE over all their truths at a checkpoint, the worst truth, and
the wall time (issue 29's learning figures).

    python scripts/issue29_table.py --at 40 base=results/i29/base-*/results.csv \
        weak=results/i29/weak-*/results.csv
"""

from __future__ import annotations

import argparse
import csv
import glob
import math
import statistics

COLUMNS = ("r_w1", "r_w2", "r_alpha1", "rn_w1", "rn_w2", "rn_alpha1")


def pooled(pattern: str, at: int) -> tuple[list[dict], float]:
    """Rows at iteration ``at`` of every CSV matching ``pattern`` (truths renamed seed:index),
    and the summed wall time (the largest elapsed_seconds per truth; 0 when not recorded)."""
    rows, wall = [], 0.0
    for path in sorted(glob.glob(pattern)):
        last: dict[str, float] = {}
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                key = f"{path}:{row['truth']}"
                if row.get("elapsed_seconds"):
                    last[key] = max(last.get(key, 0.0), float(row["elapsed_seconds"]))
                if int(float(row["iteration"])) == at:
                    rows.append({"truth": key, **row})
        wall += sum(last.values())
    return rows, wall


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="NAME=GLOB of results CSVs")
    p.add_argument("--at", type=int, default=40)
    args = p.parse_args()
    print("| run | truths | " + " | ".join(COLUMNS) + " | naming certainty | wall |")
    print("|---|---|" + "---|" * (len(COLUMNS) + 2))
    for spec in args.runs:
        name, pattern = spec.split("=", 1)
        rows, wall = pooled(pattern, args.at)
        if not rows:
            raise SystemExit(f"{name}: no rows at iteration {args.at} in {pattern}")
        cells = []
        for col in COLUMNS:
            v = [float(r[col]) for r in rows]
            se = statistics.stdev(v) / math.sqrt(len(v)) if len(v) > 1 else 0.0
            worst = min(range(len(v)), key=v.__getitem__)
            cells.append(f"{statistics.mean(v):.2f} ± {se:.2f} ({v[worst]:.2f})")
        cert = [float(r["naming_certainty"]) for r in rows if r.get("naming_certainty")]
        c = f"{statistics.mean(cert):.2f}" if cert else "—"
        w = f"{wall / 60:.1f} min" if wall else "—"
        print(f"| {name} | {len(rows)} | " + " | ".join(cells) + f" | {c} | {w} |")


if __name__ == "__main__":
    main()
