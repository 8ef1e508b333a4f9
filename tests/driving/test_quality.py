"""Credibility of the query database: on the asphalt, plausible headings, no overlaps."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.driving.builder import MIN_CLEARANCE, acceptable, descendants
from app.driving.clips import segment_clip
from app.driving.dynamics import CAR_LENGTH, CAR_WIDTH, footprint_gap, in_collision
from app.driving.quality import gaps, heading_deviation, segment_quality, summary
from app.driving.report import database_quality, database_report, markdown, summary_lines
from app.driving.sampling import MANOEUVRES
from tests.driving.helpers import random_poses

DRIFT = MANOEUVRES.index("drift_shoulder")


def _straight(x: float, y0: float = 0.0, v: float = 0.5, theta: float = np.pi / 2, t: int = 51):
    ys = y0 + v * 0.1 * np.arange(t)
    return np.stack([np.full(t, x), ys, np.full(t, theta), np.full(t, v)], axis=-1)


def test_footprint_gap_known_values():
    a = np.array([0.0, 0.0, np.pi / 2, 0.0])
    assert footprint_gap(a, [0.0, 0.3, np.pi / 2, 0.0]) == pytest.approx(0.3 - CAR_LENGTH)
    assert footprint_gap(a, [0.17, 0.0, np.pi / 2, 0.0]) == pytest.approx(0.17 - CAR_WIDTH)
    assert footprint_gap(a, [0.0, 0.1, 0.0, 0.0]) == 0.0  # overlapping
    # Corner to corner along the diagonal.
    b = np.array([0.2, 0.3, np.pi / 2, 0.0])
    dx, dy = 0.2 - CAR_WIDTH, 0.3 - CAR_LENGTH
    assert footprint_gap(a, b) == pytest.approx(math.hypot(dx, dy))


def test_gap_is_zero_exactly_where_footprints_overlap():
    rng = np.random.default_rng(0)
    a, b = random_poses(rng, 500, 0.2), random_poses(rng, 500, 0.2)
    g = gaps(a, b)
    np.testing.assert_array_equal(g == 0.0, in_collision(a, b))
    near = g < 0.1
    np.testing.assert_allclose(g[near], footprint_gap(a[near], b[near]))


def test_segment_quality_of_constructed_segments():
    lane = _straight(0.17)
    shoulder = _straight(0.29)
    grass = _straight(0.4)
    turned = _straight(0.0, theta=np.pi / 2 + math.radians(50))
    env = _straight(-0.17, y0=0.5)
    q = segment_quality(np.stack([lane, shoulder, grass, turned]), env)
    np.testing.assert_array_equal(q["on_asphalt"], [True, False, False, True])
    np.testing.assert_array_equal(q["on_road"], [True, True, False, True])
    assert q["max_heading"][3] == pytest.approx(math.radians(50))
    assert not q["collision"].any()
    hit = segment_quality(lane, _straight(0.17, y0=0.1))
    assert hit["collision"] and hit["min_gap"] == 0.0 and hit["collision_steps"] == 51
    assert heading_deviation(np.array([0, 0, -np.pi / 2, 0])) == pytest.approx(np.pi)
    s = summary(q, np.array([False, True, False, False]))
    assert s["segments"] == 4 and s["heading_over_45"] == 0.25 and s["overlaps"] == 0
    assert s["on_asphalt_unlabelled"] == pytest.approx(2 / 3)


def test_default_database_meets_the_quality_thresholds(default_settings_db):
    """Issue 10: on the asphalt ≥ 99 % of segments, no heading beyond 45°, no overlap."""
    db = default_settings_db
    q = database_quality(db)
    drift = db.manoeuvre == DRIFT
    s = summary(q, drift)
    assert s["on_asphalt"] >= 0.99
    assert s["on_asphalt_unlabelled"] == 1.0  # only labelled drifts leave the asphalt
    assert s["on_road"] == 1.0  # drifts stay on the shoulder, in view
    assert s["heading_over_45"] == 0.0 and s["heading_over_30"] == 0.0
    assert s["overlaps"] == 0 and q["min_gap"].min() >= MIN_CLEARANCE
    assert s["env_on_road"] == 1.0
    assert q["ends_on_asphalt"].all()  # every continuation starts on the asphalt
    assert 0 < drift.sum() <= 0.01 * drift.size  # drifts exist and are rare


def test_every_manoeuvre_and_family_occurs(default_settings_db):
    counts = np.bincount(default_settings_db.manoeuvre.ravel(), minlength=len(MANOEUVRES))
    assert (counts > 0).all(), dict(zip(MANOEUVRES, counts, strict=True))
    assert counts.max() < 0.25 * counts.sum()


def test_options_of_a_subquery_usually_differ_in_manoeuvre(default_settings_db):
    m = default_settings_db.manoeuvre
    same = np.mean([m[:, 2 * p + 1] == m[:, 2 * p + 2] for p in range(3)])
    assert same < 0.05


def test_stored_segments_pass_the_builders_checks(default_settings_db):
    db = default_settings_db
    tree = db.tree_states(7)
    ok = acceptable(tree.ego_states[0], tree.env_states[0], db.manoeuvre[7])
    assert ok.all()


def test_descendants_in_heap_order():
    below = descendants(2)
    assert below[0].all()
    assert np.flatnonzero(below[1]).tolist() == [1, 3, 4]
    assert np.flatnonzero(below[2]).tolist() == [2, 5, 6]
    assert np.flatnonzero(below[4]).tolist() == [4]


def test_report_has_spreads_and_option_differences(default_settings_db):
    report = database_report(default_settings_db)
    assert report["quality"]["overlaps"] == 0
    spread = report["feature_spread"]
    assert list(spread) == list(default_settings_db.feature_names)
    assert all(f["raw_std"] > 0 for f in spread.values())
    diff = report["option_difference"]
    assert diff["pairs"] == 3 * len(default_settings_db)
    assert diff["distance"]["q0"] >= default_settings_db.min_option_distance
    text = markdown(report)
    assert "| segments with an overlap | 0 |" in text and "## Option differences" in text
    assert any("overlaps: 0" in line for line in summary_lines(report))


def test_clip_flags_collisions():
    ego = _straight(0.0)
    env = _straight(0.0, y0=0.5, v=0.0)  # a stopped car the ego runs into
    clip = segment_clip(ego, env, np.zeros(5), np.zeros(5))
    hits = np.flatnonzero(in_collision(ego, env)).tolist()
    assert clip["collision"] == {"any": True, "steps": hits} and hits
    assert clip["min_gap"] == 0.0
    free = segment_clip(ego, _straight(0.17), np.zeros(5), np.zeros(5))
    assert free["collision"] == {"any": False, "steps": []}
    assert free["min_gap"] == pytest.approx(0.17 - CAR_WIDTH, abs=1e-4)


def test_database_clips_carry_manoeuvre_and_no_collision(small_db):
    for clip in small_db.query_clips(4):
        assert clip["manoeuvre"] in MANOEUVRES
        assert clip["collision"] == {"any": False, "steps": []}
        assert clip["min_gap"] >= MIN_CLEARANCE
