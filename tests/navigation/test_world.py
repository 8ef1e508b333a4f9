"""The navigation ``WORLD`` conforms to ``app.worlds.base.World``."""

from __future__ import annotations

import os

import numpy as np
import pytest

from app.navigation.querydb import NavigationDatabase, NavigationDatabaseError
from app.navigation.world import WORLD
from app.worlds.base import RENDERERS
from app.worlds.registry import database_world, get_world


def test_world_attributes():
    assert get_world("navigation") is WORLD
    assert WORLD.name == "navigation" and WORLD.renderer == "topdown" in RENDERERS
    assert WORLD.attention_checks is False and WORLD.text["agent"] == "the blue robot"
    assert all(WORLD.text[k] for k in ("agent", "task", "instructions", "rating_prompt"))
    assert "(" not in WORLD.text["agent"]  # the legend reads "You (the blue robot)"
    assert "car" not in WORLD.text["preparing"] + WORLD.text["rating_prompt"]
    assert WORLD.title and WORLD.description


def test_load_reads_its_files_and_refuses_others(nav_file, tmp_path):
    assert database_world(nav_file) == "navigation"
    assert isinstance(WORLD.load(str(nav_file)), NavigationDatabase)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(NavigationDatabaseError, match="bad.npz"):
        WORLD.load(str(bad))


def test_rating_items_come_from_the_database(nav_db):
    pytest.importorskip("app.worlds.db_rating")  # helper C's generic planner
    w = [np.array([1.0, -1.0, 0.5, 0.0, -0.5]), np.array([-1.0, 0.5, 0.0, 1.0, 0.0])]
    plan = WORLD.plan_rating_item(nav_db, w, np.random.default_rng(0), allowed=np.arange(20))
    assert 0 <= plan.db_query < 20 and plan.weights and plan.record
    for p in plan.plans.values():
        assert p.clip()["format"] == "rdyn-topdown/1"


def test_a_demo_study_on_a_navigation_database(nav_file, tmp_path, monkeypatch, capsys):
    from sqlalchemy import select

    from app.cli import main
    from app.study.config import StudyConfig
    from app.study.db import make_engine, make_sessionmaker
    from app.study.models import Study

    for key in [k for k in os.environ if k.startswith("RDYN_")]:
        monkeypatch.delenv(key)
    url = f"sqlite:///{tmp_path / 'demo.sqlite3'}"
    env = {"DATABASE_URL": url, "RDYN_ENVIRONMENT": "test", "RDYN_ADMIN_TOKEN": "t" * 20}
    for key, value in {**env, "RDYN_SECRET_KEY": "a-navigation-demo-secret"}.items():
        monkeypatch.setenv(key, value)
    assert main(["db", "upgrade"]) == 0
    demo = ["demo", "--query-db", str(nav_file), "--queries", "3", "--samples", "40"]
    assert main(demo) == 0, capsys.readouterr().out
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        study = session.scalars(select(Study)).one()
        config = StudyConfig.from_json(study.config)
    engine.dispose()
    assert study.status == "open" and study.name == "Robot in a hallway (demo)"
    assert config.public_title == WORLD.text["public_title"] and config.query_db_features == 5
    capsys.readouterr()
    assert main([*demo, "--slug", "big", "--queries", "19"]) == 2  # 20 queries less 2
    assert "n_queries" in capsys.readouterr().out
