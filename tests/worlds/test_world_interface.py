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


def test_driving_words_are_todays_exactly() -> None:
    from app.study.session.state import PREPARING_RATING

    assert DRIVING.text["rating_prompt"] == "I would like to ride this car."
    assert PREPARING_RATING.format(number=2, preparing=DRIVING.text["preparing"]) == (
        "Computing the clips of rating 2 from your answers: each car's driving is planned "
        "for you. This takes a few seconds, and can take a minute when many participants finish "
        "at the same time."
    )
    assert DRIVING.text["public_title"] == "How people judge driving"


def test_the_world_block_of_a_world_without_the_hook(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    from tests.worlds.toy import WORLD as TOY

    monkeypatch.setitem(registry.BUILT_IN, "toy", "tests.worlds.toy")
    db = load_query_database(save_toy_database(tmp_path / "toy.npz", n=4))
    block = registry.world_block(db)
    assert block == {"name": "toy", "title": TOY.title, "renderer": "topdown", "text": TOY.text}
    assert block["text"] is not TOY.text  # a copy: the state never edits the world's words


def test_the_design_holds_what_it_is_told_with_the_same_draws() -> None:
    from app.driving.rating import HELD, design, mode_validation_weights

    hats = [np.array([1.0, -2.0, 0.5, 3.0, -1.0]), np.array([0.3, 0.3, -1.0, 2.0, 1.0])]
    held, _ = design(hats, np.random.default_rng(8))
    free, _ = design(hats, np.random.default_rng(8), held=())
    expected = mode_validation_weights(hats, np.random.default_rng(8))
    assert HELD == (0, 3) and all(np.array_equal(held[n], expected[n]) for n in expected)
    others = [1, 2, 4]
    for j in (0, 1):
        p, f = held[f"w{j + 1}_perturbed"], free[f"w{j + 1}_perturbed"]
        np.testing.assert_array_equal(p[list(HELD)], hats[j][list(HELD)])
        assert np.all(f[list(HELD)] != hats[j][list(HELD)])  # perturbed too
        np.testing.assert_array_equal(p[others], f[others])  # the same draws
    np.testing.assert_array_equal(held["random"], free["random"])


def test_simulate_finds_the_worlds_default_database(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    import argparse

    from app.experiments import worlds

    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(world="navigation", database=None, modes=2,
                              transition_prior="uniform")  # fmt: skip
    with pytest.raises(SystemExit) as exc:
        worlds.load_world(args)
    message = str(exc.value)
    assert "data/navigation-s2-n10000-seed0.npz" in message
    assert "`rdyn build-queries --world navigation --n 10000 --subqueries 2 --seed 0`" in message
    from app.navigation.querydb import build_navigation_database

    (tmp_path / "data").mkdir()
    build_navigation_database(3, subqueries=1, seed=1).save(worlds.DEFAULT_DATABASES["navigation"])
    args.database = None
    features, spec, info = worlds.load_world(args)
    assert features.shape == (3, 3, 5) and info["database"].startswith("data/navigation-s2")
