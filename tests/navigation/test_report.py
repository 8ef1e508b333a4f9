"""The credibility checks: 0 on a built database, and they do find violations."""

from __future__ import annotations

import numpy as np

from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.contact_sheet import contact_sheet
from app.navigation.report import CHECKS, check_segments, markdown, report


def test_a_built_database_passes_every_check(nav_db, tmp_path):
    rep = report(nav_db)
    assert rep["database"]["segments"] == 140
    assert set(CHECKS) <= set(rep["counts"])
    assert rep["counts"] == dict.fromkeys(rep["counts"], 0)
    assert rep["robot_gap"]["q0"] >= 0.1 and rep["ped_gap"]["q0"] >= 0.02
    assert "| robot_overlaps | 0 |" in markdown(rep)
    queries = contact_sheet(nav_db, tmp_path / "sheet.png", count=3)
    assert len(queries) == 3 and (tmp_path / "sheet.png").stat().st_size > 20_000


def _segment():
    """A robot driving along the hallway's middle and two people standing by the wall."""
    t = np.arange(rb.STEPS + 1) * rb.DT
    robot = np.stack([1 + t, np.full_like(t, 2.0), 0 * t, np.ones_like(t)], axis=-1)
    person = np.stack([np.full_like(t, 8.0), np.full_like(t, 0.5), 0 * t, 0 * t, 0 * t], axis=-1)
    return robot, np.stack([person, person + np.array([2.0, 0, 0, 0, 0])])


def test_the_checks_find_overlaps_and_walls():
    robot, peds = _segment()
    clean = check_segments(robot, peds)
    assert not any(bool(clean[k]) for k in CHECKS)
    bumped = peds.copy()
    bumped[0, 10:, :2] = robot[10:, :2] + [0.4, 0.0]  # 0.4 m centre to centre: overlap
    c = check_segments(robot, bumped)
    assert c["robot_overlaps"] and c["robot_below_clearance"] and c["robot_gap"] < 0
    close = peds.copy()
    close[1, :, 0] = close[0, :, 0] + 2 * pd.RADIUS - 0.05
    assert check_segments(robot, close)["pedestrian_overlaps"]
    through = peds.copy()
    through[0, 15:, 1] = -0.4  # into the wall below (x = 8 is no doorway)
    assert check_segments(robot, through)["pedestrians_off_floor"]
    assert not check_segments(robot, through)["robot_off_floor"]
    walled = robot.copy()
    walled[20:, 1] = 3.9  # the robot's disc crosses the upper wall
    assert check_segments(walled, peds)["robot_off_floor"]
    door = peds.copy()
    door[0, :, :2] = [5.0, -1.0]  # in a side corridor (a doorway at x = 5): on the floor
    assert not check_segments(robot, door)["pedestrians_off_floor"]


def test_the_drawn_floor_is_the_checked_floor():
    """The clip's floor polygon and ``on_floor`` (for a tiny disc) agree on random points."""
    from matplotlib.path import Path

    from app.navigation.scene import floor_outline, on_floor

    xy = np.random.default_rng(0).uniform([-4, -4], [18, 8], size=(20_000, 2))
    inside = Path(floor_outline()).contains_points(xy)
    assert 0.2 < inside.mean() < 0.8
    np.testing.assert_array_equal(inside, on_floor(xy, 1e-9))
