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
