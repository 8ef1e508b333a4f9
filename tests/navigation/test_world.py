"""The navigation ``WORLD`` conforms to ``app.worlds.base.World``."""

from __future__ import annotations

import numpy as np
import pytest

from app.navigation.querydb import NavigationDatabase, NavigationDatabaseError
from app.navigation.world import WORLD
from app.worlds.base import RENDERERS
from app.worlds.registry import database_world, get_world


def test_world_attributes():
    assert get_world("navigation") is WORLD
    assert WORLD.name == "navigation" and WORLD.renderer == "topdown" in RENDERERS
    assert WORLD.attention_checks is False and WORLD.text["agent"] == "the robot (blue)"
    assert all(WORLD.text[k] for k in ("agent", "task", "instructions"))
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
