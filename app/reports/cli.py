"""`rdyn querydb-report`: the quality report and contact sheet of a query database."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DEFAULT_OUT = "results/querydb"


def register(sub: argparse._SubParsersAction) -> None:
    """Register the report subcommands on an argparse subparsers object."""
    p = sub.add_parser(
        "querydb-report",
        help="quality report (JSON, Markdown) and contact sheet (PNG) of a query database",
        description="Re-simulate every query of a database and report how credible its clips "
        "are (on the asphalt, heading, overlaps, distances), how much the features vary and "
        "how far apart the options of each sub-query are; draw a contact sheet of random "
        "queries.",
    )
    p.add_argument("database", help="query database .npz (rdyn build-queries)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    p.add_argument("--sheet-queries", type=int, default=24, help="queries on the contact sheet")
    p.add_argument("--sheet-seed", type=int, default=0, help="seed choosing those queries")
    p.set_defaults(func=run_querydb_report)


def run_querydb_report(args: argparse.Namespace) -> int:
    """Write querydb-report.json, querydb-report.md and querydb-contact-sheet.png; exit code."""
    from app.worlds.registry import load_query_database

    try:
        db = load_query_database(args.database)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if db.world != "driving":
        problem = f"{args.database} is a {db.world} database; querydb-report reports driving ones"
        print(f"error: {problem} (docs/worlds.md: each world's own report)", file=sys.stderr)
        return 2
    from app.driving.report import database_report, markdown, summary_lines
    from app.reports.contact_sheet import contact_sheet

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = database_report(db)
    sheet = out / "querydb-contact-sheet.png"
    report["contact_sheet"] = {
        "path": sheet.name,
        "queries": contact_sheet(db, sheet, count=args.sheet_queries, seed=args.sheet_seed),
    }
    (out / "querydb-report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "querydb-report.md").write_text(markdown(report))
    for line in summary_lines(report):
        print(line)
    print(f"wrote {out / 'querydb-report.json'}, {out / 'querydb-report.md'}, {sheet}")
    return 0
