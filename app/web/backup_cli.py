"""`rdyn backup DEST`, `rdyn backup --check FILE`, `rdyn restore SRC`: the study database's
backups (``app.study.backup``, ``app.study.backup_check``) on the database of DATABASE_URL."""

from __future__ import annotations

import argparse
import sqlite3
import time
from pathlib import Path

from app.web.settings import Settings


def register(sub: argparse._SubParsersAction) -> None:
    """Add `backup` and `restore` to the `rdyn` parser."""
    backup = sub.add_parser(
        "backup",
        help="copy the study database (DATABASE_URL) while the server runs; or check a backup",
    )
    backup.add_argument("dest", nargs="?", help="the backup file to write (must not exist)")
    backup.add_argument("--force", action="store_true", help="replace an existing DEST")
    backup.add_argument(
        "--check",
        metavar="BACKUP",
        help="instead: check a backup (a SQLite file, or a restored database's URL): "
        "integrity, counts, every participant's latest posterior replayed bit for bit",
    )
    backup.set_defaults(func=run_backup)
    restore = sub.add_parser("restore", help="restore a backup into DATABASE_URL (empty)")
    restore.add_argument("src", help="a file written by `rdyn backup`")
    restore.add_argument("--force", action="store_true", help="replace a non-empty database")
    restore.set_defaults(func=run_restore)


def run_backup(args: argparse.Namespace) -> int:
    """Write a backup of DATABASE_URL to DEST, or check the backup --check."""
    from app.study import backup

    if args.check:
        return run_check(args.check)
    if not args.dest:
        print("rdyn backup: give DEST (the backup file to write) or --check BACKUP")
        return 2
    url = Settings.from_env().database_url
    try:
        report = backup.backup(url, Path(args.dest), force=args.force)
    except (backup.BackupError, sqlite3.Error, OSError) as exc:
        print(f"rdyn backup: {exc}")
        return 2
    print(f"backup of {display(url)} written to {args.dest} ({report.summary()})")
    checked = "integrity" if backup.is_sqlite(url) else "archive (pg_restore --list)"
    print(f"{checked} ok; schema revision {report.revision}")
    return 0


def run_restore(args: argparse.Namespace) -> int:
    """Restore SRC into DATABASE_URL; say whether the schema needs `rdyn db upgrade`."""
    from app.study import backup

    url = Settings.from_env().database_url
    try:
        report = backup.restore(Path(args.src), url, force=args.force)
    except (backup.BackupError, sqlite3.Error, OSError) as exc:
        print(f"rdyn restore: {exc} (nothing was changed)")
        return 2
    print(f"restored {args.src} into {display(url)} ({report.summary()})")
    head = backup.head_revision()
    if report.revision != head:
        print(
            f"the backup's schema is revision {report.revision}, this code's is {head}: "
            "run `rdyn db upgrade` before `rdyn serve`"
        )
    else:
        print(f"schema revision {head} (current): ready for `rdyn serve`")
    return 0


def run_check(target: str) -> int:
    """Check a backup: 0 if it is good, 1 if not (every problem printed), 2 if unreadable."""
    from app.study import backup, backup_check

    t0 = time.perf_counter()

    def progress(k: int, n: int) -> None:
        if k % 100 == 0 or k == n:
            print(f"  replayed {k}/{n} participants", flush=True)

    try:
        report = backup_check.check(target, progress=progress)
    except (backup.BackupError, sqlite3.Error, OSError) as exc:
        print(f"rdyn backup --check: {exc}")
        return 2
    held = ", ".join(f"{n} {label}" for label, n in report.counts.items())
    print(f"{display(target)}: schema revision {report.revision}; {held}")
    for problem in report.problems:
        print(f"PROBLEM {problem}")
    verdict = "good" if report.ok else f"NOT good ({len(report.problems)} problems)"
    none = f", {report.without_posterior} without one yet" if report.without_posterior else ""
    print(
        f"backup {verdict}: {report.replayed} of {report.participants} participants' latest "
        f"posteriors replay bit for bit{none} ({time.perf_counter() - t0:.1f} s)"
    )
    return 0 if report.ok else 1


def display(url: str) -> str:
    """``url`` with its password hidden."""
    from sqlalchemy import make_url

    return make_url(url).render_as_string(hide_password=True) if "://" in url else url
