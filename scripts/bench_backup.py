"""Backup figures (not a test): how long `rdyn backup`, `rdyn restore` and `rdyn backup --check`
take on a SQLite database of ``--participants`` finished participants.

Builds the database in a temporary folder: `rdyn db upgrade`, `rdyn demo` (the default study:
N = 10 queries, M = 1000 samples, 3 rating items, the 10 000-query database, built if missing),
`rdyn dry-run --n SEED_PARTICIPANTS` (whole sessions through the HTTP flow, in-process), then
clones those participants' rows (new ids, the same seed and answers: each clone's posteriors
still replay) up to ``--participants``. Then times each command as a subprocess, the backup and
restore ``--repeat`` times (median), the check once (it replays every latest posterior).
``--postgresql URL`` (a server, e.g. ``scripts/pg_test_server.sh url``): the same rows copied
into a new database there, then `rdyn backup` (pg_dump), `rdyn restore` (pg_restore) into a
second new database and the check of it, timed; both databases are dropped at the end.
Timings are of this machine at this moment.
"""

from __future__ import annotations

import argparse
import os
import re
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SEED_PARTICIPANTS = 3


def rdyn(*args: str, url: str) -> tuple[float, str]:
    """Run `rdyn ARGS` on DATABASE_URL ``url``; its wall time and output (fail loudly)."""
    env = {**os.environ, "DATABASE_URL": url, "RDYN_LEARNING_WORKERS": "0"}
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", *args], cwd=ROOT, env=env, capture_output=True, text=True
    )
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"rdyn {' '.join(args)} failed:\n{done.stdout}{done.stderr}")
    return seconds, done.stdout


def copy_seconds(out: str) -> float:
    """The seconds a backup or restore reports for its copy and check ("... in 0.35 s: ...")."""
    return float(re.search(r" in ([0-9.]+) s: ", out).group(1))


def clone_participants(db: Path, total: int) -> None:
    """Copy the participants' rows (every table with a participant_id, and their ratings)
    until the database holds ``total`` participants."""
    conn = sqlite3.connect(db)
    tables = [
        name
        for (name,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
        if "participant_id" in columns(conn, name)
    ]
    originals = [r[0] for r in conn.execute("SELECT id FROM participants")]
    with conn:
        for k in range(total - len(originals)):
            clone_one(conn, originals[k % len(originals)], str(uuid.uuid4()), tables)
    conn.close()


def columns(conn: sqlite3.Connection, table: str) -> list[str]:
    return [r[1] for r in conn.execute(f"PRAGMA table_info({table})")]


def clone_one(conn: sqlite3.Connection, source: str, new: str, tables: list[str]) -> None:
    cols = [c for c in columns(conn, "participants") if c not in ("id", "external_id")]
    names = ", ".join(cols)
    conn.execute(
        f"INSERT INTO participants (id, {names}) SELECT ?, {names} FROM participants WHERE id = ?",
        (new, source),
    )
    for table in tables:
        if table == "participant_tokens":
            continue  # a clone needs no token (and token hashes are unique)
        cols = [c for c in columns(conn, table) if c not in ("id", "participant_id")]
        names = ", ".join(cols)
        if table == "rating_items":  # each item's ratings follow it
            items = conn.execute(
                "SELECT id FROM rating_items WHERE participant_id = ?", (source,)
            ).fetchall()
            for (item,) in items:
                conn.execute(
                    f"INSERT INTO rating_items (participant_id, {names}) SELECT ?, {names}"
                    " FROM rating_items WHERE id = ?",
                    (new, item),
                )
                new_item = conn.execute("SELECT last_insert_rowid()").fetchone()[0]
                rcols = ", ".join(c for c in columns(conn, "ratings") if c not in ("id", "item_id"))
                conn.execute(
                    f"INSERT INTO ratings (item_id, {rcols}) SELECT ?, {rcols} FROM ratings"
                    " WHERE item_id = ?",
                    (new_item, item),
                )
            continue
        conn.execute(
            f"INSERT INTO {table} (participant_id, {names}) SELECT ?, {names} FROM {table}"
            " WHERE participant_id = ?",
            (new, source),
        )


def copy_to_postgresql(db: Path, url: str) -> None:
    """Copy every row of the SQLite study database ``db`` into the migrated database ``url``."""
    from sqlalchemy import create_engine, insert, select

    from app.study.models import Base

    source, target = create_engine(f"sqlite:///{db}"), create_engine(url)
    with source.connect() as src, target.begin() as dst:
        for table in Base.metadata.sorted_tables:
            rows = src.execute(select(table)).mappings()
            while chunk := [dict(r) for r in rows.fetchmany(50)]:
                dst.execute(insert(table), chunk)
    source.dispose()
    target.dispose()


def bench_postgresql(db: Path, server: str, folder: Path, repeat: int, check: bool) -> None:
    """Time backup, restore and check on PostgreSQL databases made on ``server``."""
    from sqlalchemy import create_engine, make_url, text

    admin = create_engine(server, isolation_level="AUTOCOMMIT")
    names = [f"rdyn_bench_{uuid.uuid4().hex[:8]}" for _ in range(2)]
    url_of = [make_url(server).set(database=n).render_as_string(hide_password=False) for n in names]
    try:
        with admin.connect() as conn:
            for name in names:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
        rdyn("db", "upgrade", url=url_of[0])
        copy_to_postgresql(db, url_of[0])
        times: dict[str, list[tuple[float, float]]] = {"backup": [], "restore": []}
        for k in range(repeat):
            dump = folder / f"backup{k}.dump"
            seconds, out = rdyn("backup", str(dump), url=url_of[0])
            times["backup"].append((seconds, copy_seconds(out)))
            force = ["--force"] if k else []
            seconds, restore_out = rdyn("restore", *force, str(dump), url=url_of[1])
            times["restore"].append((seconds, copy_seconds(restore_out)))
        print(out.strip())
        report(times, repeat, "PostgreSQL")
        if check:
            seconds, out = rdyn("backup", "--check", url_of[1], url=url_of[1])
            print(out.strip().splitlines()[-1])
            print(f"rdyn backup --check (PostgreSQL, restored): {seconds:.1f} s (wall)")
    finally:
        with admin.connect() as conn:
            for name in names:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def report(times: dict[str, list[tuple[float, float]]], repeat: int, backend: str) -> None:
    for command, runs in times.items():
        wall = statistics.median(t for t, _ in runs)
        own = statistics.median(t for _, t in runs)
        print(
            f"rdyn {command} ({backend}): median {own:.2f} s copying and checking, {wall:.2f} s "
            f"wall (with the interpreter's start) of {repeat}"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3, help="backups and restores timed")
    parser.add_argument("--no-check", action="store_true", help="skip timing the check")
    parser.add_argument("--postgresql", default=None, help="also on this PostgreSQL server")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="rdyn-bench-backup-") as tmp:
        folder = Path(tmp)
        db = folder / "study.sqlite3"
        url = f"sqlite:///{db}"
        rdyn("db", "upgrade", url=url)
        rdyn("demo", url=url)
        print(f"driving {SEED_PARTICIPANTS} participants through the study ...", flush=True)
        rdyn("dry-run", "--study", "demo", "--n", str(SEED_PARTICIPANTS), url=url)
        clone_participants(db, args.participants)
        print(f"database: {db.stat().st_size / 1e6:.0f} MB, {args.participants} participants")
        times: dict[str, list[tuple[float, float]]] = {"backup": [], "restore": []}
        for k in range(args.repeat):
            dest = folder / f"backup{k}.sqlite3"
            seconds, out = rdyn("backup", str(dest), url=url)
            times["backup"].append((seconds, copy_seconds(out)))
            restored = folder / f"restored{k}.sqlite3"
            seconds, restore_out = rdyn("restore", str(dest), url=f"sqlite:///{restored}")
            times["restore"].append((seconds, copy_seconds(restore_out)))
            restored.unlink()
            if k:
                dest.unlink()
        print(out.strip())
        report(times, args.repeat, "SQLite")
        if not args.no_check:
            seconds, out = rdyn("backup", "--check", str(folder / "backup0.sqlite3"), url=url)
            print(out.strip().splitlines()[-1])
            print(f"rdyn backup --check: {seconds:.1f} s (wall)")
        if args.postgresql:
            bench_postgresql(db, args.postgresql, folder, args.repeat, not args.no_check)
    return 0


if __name__ == "__main__":
    sys.exit(main())
