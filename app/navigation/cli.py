"""``rdyn build-queries --world navigation``: build, check and save a navigation database.

``build_queries(argv)`` parses the options after ``--world navigation`` (also runnable as
``python -m app.navigation.cli``), builds the database, writes it atomically, prints the
credibility counts and optionally writes the Markdown report and a contact sheet. Exit codes:
0 done, 2 bad options or a failed build (nothing written).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from app.navigation.querydb import MIN_OPTION_DISTANCE, build_navigation_database

DEFAULT_OUT = "data/navigation-s{S}-n{N}-seed{SEED}.npz"


def parser() -> argparse.ArgumentParser:
    """The options of ``rdyn build-queries --world navigation``."""
    p = argparse.ArgumentParser(
        prog="rdyn build-queries --world navigation",
        description="Build N hierarchical social-navigation queries (q0 + s sub-queries).",
    )
    p.add_argument("--n", type=int, default=10000, help="number of queries (default 10000)")
    p.add_argument("--subqueries", type=int, default=2, help="sub-queries per query (default 2)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default=None, help=f"output .npz (default {DEFAULT_OUT})")
    p.add_argument(
        "--min-distance",
        type=float,
        default=MIN_OPTION_DISTANCE,
        help=f"near-duplicate threshold, scaled feature units (default {MIN_OPTION_DISTANCE})",
    )
    p.add_argument("--report", type=Path, help="also write the credibility report (Markdown)")
    p.add_argument("--contact-sheet", type=Path, help="also draw a contact sheet (PNG)")
    p.add_argument("--sheet-count", type=int, default=12, help="queries on the contact sheet")
    return p


def build_queries(argv: list[str]) -> int:
    """Build the navigation database the options ``argv`` describe; return the exit code."""
    try:
        args = parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad option (2, message printed)
        return int(exc.code or 0)
    if args.n < 1 or args.subqueries < 1:
        print("error: --n and --subqueries must be at least 1", file=sys.stderr)
        return 2
    if not args.min_distance >= 0:
        print("error: --min-distance must be >= 0", file=sys.stderr)
        return 2
    out = Path(args.out or DEFAULT_OUT.format(S=args.subqueries, N=args.n, SEED=args.seed))
    print(f"building {args.n} navigation queries, s={args.subqueries}, seed={args.seed}",
          flush=True)  # fmt: skip
    start = time.perf_counter()
    try:
        db = build_navigation_database(
            args.n, args.subqueries, args.seed, min_option_distance=args.min_distance,
            progress=lambda msg: print(f"  {msg}", flush=True),
        )  # fmt: skip
        out.parent.mkdir(parents=True, exist_ok=True)
        db.save(out)
    except (RuntimeError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - start
    print(f"path: {out}")
    print(f"checksum: {db.checksum}")
    print(f"queries: {len(db)} ({db.n_nodes} segments each)")
    print(f"build time: {elapsed:.1f} s", flush=True)
    from app.navigation import report

    rep = report.report(db)
    for line in report.summary_lines(rep):
        print(line)
    if args.report:
        args.report.parent.mkdir(parents=True, exist_ok=True)
        args.report.write_text(report.markdown(rep))
        print(f"report: {args.report}")
    if args.contact_sheet:
        from app.navigation.contact_sheet import contact_sheet

        contact_sheet(db, args.contact_sheet, count=args.sheet_count)
        print(f"contact sheet: {args.contact_sheet}")
    return 0


if __name__ == "__main__":
    raise SystemExit(build_queries(sys.argv[1:]))
