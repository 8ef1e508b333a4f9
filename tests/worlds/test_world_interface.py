"""The world interface (issue 30): driving behind it changes no checksum, plan or clip; the
registry opens any world's database and refuses other files clearly; `rdyn worlds` and
`rdyn build-queries --world`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.driving.querydb import QueryDatabase, build_query_database
from app.driving.rating import plan_rating_item, unit_scale
from app.driving.world import WORLD as DRIVING
from app.worlds import registry
from app.worlds.base import QueryDb, World
from app.worlds.registry import UnknownWorldError, get_world, load_query_database
from tests.worlds.toy import save_toy_database

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DB = ROOT / "data" / "queries-s2-n10000-seed0.npz"


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, QueryDatabase]:
    path = tmp_path_factory.mktemp("worlds") / "q30.npz"
    db = build_query_database(30, 2, 0)
    db.save(path)
    return path, db


def test_a_driving_database_opens_through_the_registry_unchanged(small) -> None:  # noqa: ANN001
    path, built = small
    db = load_query_database(path)
    assert isinstance(db, QueryDatabase) and isinstance(db, QueryDb)
    assert db.world == "driving" and registry.database_world(path) == "driving"
    assert db.checksum == QueryDatabase.load(path).checksum == built.checksum
    assert "world" not in json.loads(str(np.load(path)["metadata"]))  # the file has no key
    assert db.clip(3, 4) == built.clip(3, 4)
    assert get_world("driving") is DRIVING
    for attribute in World.__annotations__:  # name, title, ... text, attention_checks
        assert getattr(DRIVING, attribute)


def test_the_default_database_keeps_its_recorded_checksum() -> None:
    if not DEFAULT_DB.exists():
        pytest.skip(f"{DEFAULT_DB} not built (make querydb)")
    recorded = json.loads((ROOT / "docs/figures/querydb-report.json").read_text())["database"]
    recorded = recorded["checksum"]
    assert load_query_database(DEFAULT_DB).checksum == QueryDatabase.load(DEFAULT_DB).checksum
    assert load_query_database(DEFAULT_DB).checksum == recorded


def test_the_worlds_rating_plan_is_the_direct_call_bit_for_bit(small) -> None:  # noqa: ANN001
    _, db = small
    w = np.array([[0.4, -2.0, 1.1, -1.5, 0.9], [-0.3, 0.2, 0.8, -0.9, 0.1]])  # norm > 1
    allowed = np.arange(len(db))
    new = DRIVING.plan_rating_item(db, list(w), np.random.default_rng(5), allowed=allowed,
                                   restarts=1)  # fmt: skip
    old = plan_rating_item(db, list(unit_scale(w)), np.random.default_rng(5), allowed=allowed,
                           restarts=1)  # fmt: skip
    assert new.db_query == old.db_query and new.record == old.record
    assert list(new.weights) == list(old.weights)
    for name in old.weights:
        assert new.weights[name].tobytes() == old.weights[name].tobytes()
        assert new.plans[name].clip() == old.plans[name].clip()


def test_other_files_are_refused_naming_the_file(tmp_path: Path) -> None:
    text = tmp_path / "notes.npz"
    text.write_text("not a database")
    with pytest.raises(ValueError, match=f"{text}: not a query database file"):
        load_query_database(text)
    bare = tmp_path / "bare.npz"
    np.savez(bare, x=np.zeros(3))
    with pytest.raises(ValueError, match=f"{bare}: not a query database file"):
        load_query_database(bare)
    alien = save_toy_database(tmp_path / "alien.npz")  # world "toy", not registered here
    with pytest.raises(UnknownWorldError, match=f"{alien}: unknown world 'toy'.*driving"):
        load_query_database(alien)
    with pytest.raises(FileNotFoundError):
        load_query_database(tmp_path / "missing.npz")


def test_a_registered_world_opens_its_own_files(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    monkeypatch.setitem(registry.BUILT_IN, "toy", "tests.worlds.toy")
    db = load_query_database(save_toy_database(tmp_path / "toy.npz", n=5))
    assert db.world == "toy" and len(db) == 5 and db.feature_names[0] == "progress"
    assert registry.practice_query(db, skip=[0]) == 1  # no hook: the first query not skipped
    assert registry.world_of_database(db).title == "Toy dots"


def test_rdyn_worlds_lists_each_world(capsys) -> None:  # noqa: ANN001
    assert main(["worlds"]) == 0
    out = capsys.readouterr().out
    assert "driving: Highway driving" in out
    assert "renderer: driving; rating clips: planned per reward; attention checks: yes" in out
    assert "databases: rdyn build-queries" in out
    for name in registry.BUILT_IN:
        assert f"\n{name}: " in f"\n{out}"
    assert "rdyn import-queries SPEC --out DB.npz" in out


def test_build_queries_of_an_unknown_world_is_one_error_line(capsys) -> None:  # noqa: ANN001
    assert main(["build-queries", "--world", "nosuch", "--n", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "rdyn build-queries: error: unknown world 'nosuch'; the worlds are: "
        + ", ".join(registry.BUILT_IN)
    ]


def test_build_queries_world_driving_is_todays_command(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["build-queries", "--n", "3", "--subqueries", "1", "--out", str(a)]) == 0
    argv = ["build-queries", "--world", "driving", "--n", "3", "--subqueries", "1"]
    assert main([*argv, "--out", str(b)]) == 0
    capsys.readouterr()
    assert a.read_bytes() == b.read_bytes()
