"""``build_queries`` (``rdyn build-queries --world navigation``) and ``rdyn simulate --world
navigation`` on real files."""

from __future__ import annotations

import csv

from app.cli import main
from app.navigation.cli import build_queries
from app.worlds.registry import load_query_database


def test_build_queries_writes_a_database_and_its_report(tmp_path, capsys):
    out, md = tmp_path / "db" / "nav.npz", tmp_path / "report.md"
    args = ["--n", "12", "--seed", "3", "--out", str(out), "--report", str(md)]
    assert build_queries(args) == 0
    db = load_query_database(out)
    assert db.world == "navigation" and len(db) == 12 and db.subqueries == 2
    text = capsys.readouterr().out
    assert f"checksum: {db.checksum}" in text and "robot_overlaps 0" in text
    assert "| robot_overlaps | 0 |" in md.read_text()
    assert [p.name for p in out.parent.iterdir()] == ["nav.npz"]  # no temporary file left


def test_build_queries_refuses_bad_options(tmp_path, capsys):
    out = tmp_path / "nav.npz"
    assert build_queries(["--n", "0", "--out", str(out)]) == 2
    assert "--n and --subqueries must be at least 1" in capsys.readouterr().err
    assert build_queries(["--n", "five", "--out", str(out)]) == 2
    assert "invalid int value" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert build_queries(["--n", "3", "--out", str(blocker / "nav.npz")]) == 2
    assert "error:" in capsys.readouterr().err
    assert not out.exists()


def test_simulate_runs_in_the_navigation_world(nav_file, tmp_path):
    out = tmp_path / "sim"
    args = ["simulate", "--world", "navigation", "--database", str(nav_file), "--truths", "1",
            "--queries", "2", "--samples", "64", "--out", str(out), "--quiet"]  # fmt: skip
    assert main(args) == 0
    with (out / "results.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["iteration"] for r in rows] == ["0", "1", "2"]
