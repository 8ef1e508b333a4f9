"""`rdyn build-queries`: build and save the hierarchical query database."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from app.driving.querydb import MIN_OPTION_DISTANCE, QUERY_CLEARANCE, build_query_database
from app.driving.report import database_report, summary_lines
from app.driving.sampling import DRIFT_FRACTION

DEFAULT_OUT = "data/queries-s{S}-n{N}-seed{SEED}.npz"


def register(sub: argparse._SubParsersAction) -> None:
    """Register the driving-world subcommands on an argparse subparsers object."""
    p = sub.add_parser(
        "build-queries",
        help="build the driving world's hierarchical query database",
        description="Build N random hierarchical queries (q0 + s sub-queries) and save them.",
    )
    p.add_argument("--n", type=int, default=10000, help="number of queries (default 10000)")
    p.add_argument("--subqueries", type=int, default=2, help="sub-queries per query (default 2)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default=None, help=f"output .npz (default {DEFAULT_OUT})")
    p.add_argument(
        "--min-distance",
        type=float,
        default=MIN_OPTION_DISTANCE,
        help=f"near-duplicate threshold in scaled feature units (default {MIN_OPTION_DISTANCE})",
    )
    p.add_argument(
        "--drift-fraction",
        type=float,
        default=DRIFT_FRACTION,
        help="probability that a segment in an outer lane is a labelled drift onto the "
        f"shoulder (default {DRIFT_FRACTION})",
    )
    p.add_argument(
        "--min-clearance",
        type=float,
        default=QUERY_CLEARANCE,
        help=f"footprint gap the two cars keep in every segment (default {QUERY_CLEARANCE}, "
        "the databases built so far, checksum included; 0.03 keeps the cars visibly apart)",
    )
    p.set_defaults(func=run_build_queries)


def run_build_queries(args: argparse.Namespace) -> int:
    """Build the database described by ``args``, save it and report; return the exit code."""
    if args.n < 1 or args.subqueries < 1:
        print("error: --n and --subqueries must be at least 1", file=sys.stderr)
        return 2
    if not 0 <= args.min_clearance < 1:
        print("error: --min-clearance must be in [0, 1) road units", file=sys.stderr)
        return 2
    out = Path(args.out or DEFAULT_OUT.format(S=args.subqueries, N=args.n, SEED=args.seed))
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"building {args.n} queries, s={args.subqueries}, seed={args.seed}", flush=True)
    start = time.perf_counter()
    db = build_query_database(
        args.n,
        args.subqueries,
        args.seed,
        min_option_distance=args.min_distance,
        drift_fraction=args.drift_fraction,
        min_clearance=args.min_clearance,
        progress=lambda msg: print(f"  {msg}", flush=True),
    )
    db.save(out)
    elapsed = time.perf_counter() - start
    print(f"path: {out}")
    print(f"checksum: {db.checksum}")
    print(f"queries: {len(db)} ({db.n_nodes} segments each)")
    print(f"build time: {elapsed:.1f} s")
    print("quality:")
    for line in summary_lines(database_report(db)):
        print(f"  {line}")
    return 0
