"""scripts/chaos.py at test size: participants on two ``rdyn serve`` while servers are
SIGKILLed (SQLite), and while PostgreSQL crashes and servers are SIGKILLed (PostgreSQL, a
private server: ``test_pg_restart.private_pg``). The script checks every acknowledged write
stored exactly once, everyone finished, posteriors that replay, no advisory lock left held,
no 500 and Retry-After on every 503, and exits 1 on any violation; the long loops
(≥ 100 kills, ≥ 20 restarts) are the same script with a larger ``--count``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from tests.web.test_pg_restart import PrivatePostgres, private_pg  # noqa: F401 - a fixture

ROOT = Path(__file__).resolve().parents[2]


def run_chaos(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> dict:
    """Run scripts/chaos.py ARGS (small and quick); its JSON summary (it must exit 0)."""
    out = tmp_path / "chaos.json"
    cmd = [sys.executable, str(ROOT / "scripts" / "chaos.py"), *args, "--json", str(out)]
    cmd += ["--participants", "3", "--interval", "0.5", "2", "--down", "0.5", "1.5"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    return json.loads(out.read_text())


def assert_nothing_lost(summary: dict) -> None:
    assert summary["violations"] == []
    assert summary["participants finished"] >= 1
    assert summary["answers acknowledged"] == summary["answers stored"] > 0
    assert summary["joins acknowledged"] == summary["participants stored"]
    assert summary["admin writes acknowledged"] == summary["exclusions stored"] >= 1
    assert summary["posteriors replayed"] >= summary["participants stored"]


def test_server_kills_on_sqlite_lose_no_acknowledged_write(
    tmp_path: Path, query_db_path: Path
) -> None:
    summary = run_chaos(
        tmp_path, "--fault", "server-kill", "--count", "3", "--query-db", str(query_db_path)
    )
    assert summary["backend"] == "sqlite" and summary["faults"] == {"server-kill": 3}
    assert_nothing_lost(summary)


def test_postgresql_crashes_and_server_kills_lose_no_acknowledged_write(
    tmp_path: Path,
    query_db_path: Path,
    private_pg: PrivatePostgres,  # noqa: F811 - the fixture imported above
) -> None:
    faults = ["pg-immediate", "server-kill", "pg-kill", "server-kill"]
    summary = run_chaos(
        tmp_path,
        *[arg for fault in faults for arg in ("--fault", fault)],
        "--count",
        "4",
        "--database-url",
        private_pg.url,
        "--query-db",
        str(query_db_path),
        env=private_pg.env,
    )
    assert summary["backend"].startswith("postgresql")
    assert summary["faults"] == {"pg-immediate": 1, "pg-kill": 1, "server-kill": 2}
    assert_nothing_lost(summary)
    assert summary["advisory locks held after the loop"] == 0
