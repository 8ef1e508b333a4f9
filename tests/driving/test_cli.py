"""`rdyn build-queries` end to end."""

from __future__ import annotations

from app.cli import main
from app.driving.querydb import QueryDatabase


def test_build_queries_writes_a_loadable_database(tmp_path, capsys):
    out = tmp_path / "nested" / "q.npz"
    assert main(["build-queries", "--n", "15", "--seed", "4", "--out", str(out)]) == 0
    db = QueryDatabase.load(out)
    printed = capsys.readouterr().out
    assert f"checksum: {db.checksum}" in printed
    assert str(out) in printed and "queries: 15" in printed and "build time" in printed
    assert (len(db), db.seed, db.subqueries) == (15, 4, 2)


def test_default_output_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["build-queries", "--n", "6", "--subqueries", "1", "--seed", "2"]) == 0
    path = tmp_path / "data" / "queries-s1-n6-seed2.npz"
    assert QueryDatabase.load(path).features.shape == (6, 3, 5)


def test_bad_arguments_give_an_error_code(capsys):
    assert main(["build-queries", "--n", "0"]) == 2
    assert "error" in capsys.readouterr().err


def test_build_queries_prints_a_quality_summary(tmp_path, capsys):
    assert (
        main(["build-queries", "--n", "12", "--seed", "1", "--out", str(tmp_path / "q.npz")]) == 0
    )
    printed = capsys.readouterr().out
    assert "segments fully on the asphalt" in printed and "overlaps: 0" in printed
    assert "option distance" in printed


def test_querydb_report_writes_json_markdown_and_contact_sheet(tmp_path, capsys):
    import json

    db_path = tmp_path / "q.npz"
    assert main(["build-queries", "--n", "10", "--seed", "3", "--out", str(db_path)]) == 0
    out = tmp_path / "report"
    code = main(["querydb-report", str(db_path), "--out", str(out), "--sheet-queries", "4"])
    assert code == 0
    report = json.loads((out / "querydb-report.json").read_text())
    assert report["database"]["checksum"] == QueryDatabase.load(db_path).checksum
    assert report["quality"]["overlaps"] == 0 and report["quality"]["heading_over_45"] == 0
    assert len(report["contact_sheet"]["queries"]) == 4
    assert "# Query database report" in (out / "querydb-report.md").read_text()
    png = (out / "querydb-contact-sheet.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_querydb_report_refuses_a_bad_file(tmp_path, capsys):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    assert main(["querydb-report", str(tmp_path / "junk.npz"), "--out", str(tmp_path)]) == 2
    assert "error" in capsys.readouterr().err
