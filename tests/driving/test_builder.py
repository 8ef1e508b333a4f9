"""The query-tree builder's acceptance checks and growth (app.driving.builder), and more of the
query database: checksums, refused files, build settings and progress (app.driving.querydb)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.driving import querydb
from app.driving.builder import (
    MAX_ACCEPTED_HEADING,
    MIN_CLEARANCE,
    Forest,
    acceptable,
    descendants,
    grow,
)
from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    CAR_WIDTH,
    DT,
    INTERVALS,
    LANE_WIDTH,
    ROAD_HALF_WIDTH,
    STEPS,
)
from app.driving.features import raw_features
from app.driving.querydb import (
    FILE_FORMAT,
    FILE_VERSION,
    QueryDatabase,
    QueryDatabaseError,
    build_query_database,
    content_checksum,
    near_duplicate_pairs,
    option_distance,
)
from app.driving.sampling import MANOEUVRES
from app.driving.scenarios import FAMILIES, sample_scenarios
from app.driving.tree import level_nodes, n_nodes, parent, simulate_tree

KEEP, DRIFT = MANOEUVRES.index("keep_lane"), MANOEUVRES.index("drift_shoulder")


def car(x, y0=0.0, v=0.5, heading=0.0, x_end=None) -> np.ndarray:
    """(STEPS + 1, 4) states: lateral position x (moving linearly to x_end), heading offset
    ``heading`` from the road direction, constant speed v."""
    t = np.arange(STEPS + 1) * DT
    xs = np.linspace(x, x if x_end is None else x_end, STEPS + 1)
    return np.stack([xs, y0 + v * t, np.full_like(t, np.pi / 2 + heading), np.full_like(t, v)], 1)


FAR_ENV = car(LANE_WIDTH, y0=2.0)
EGO_IN_LANE = car(0.0)
# On the asphalt with a car heading +y the footprint reaches CAR_WIDTH / 2 across the road.
EDGE_OF_ASPHALT = ASPHALT_HALF_WIDTH - CAR_WIDTH / 2
ON_SHOULDER = 0.5 * (ASPHALT_HALF_WIDTH + ROAD_HALF_WIDTH) - CAR_WIDTH / 2 + 0.02


@pytest.mark.parametrize(
    "name, ego, env, manoeuvre, ok",
    [
        ("in lane, other car far", EGO_IN_LANE, FAR_ENV, KEEP, True),
        ("at the edge of the asphalt", car(EDGE_OF_ASPHALT - 1e-6), FAR_ENV, KEEP, True),
        ("just over the outer line", car(EDGE_OF_ASPHALT + 1e-3), FAR_ENV, KEEP, False),
        ("a drift that comes back", car(ON_SHOULDER, x_end=LANE_WIDTH), FAR_ENV, DRIFT, True),
        ("a drift that stays out", car(LANE_WIDTH, x_end=ON_SHOULDER), FAR_ENV, DRIFT, False),
        (
            "the same path not labelled a drift",
            car(ON_SHOULDER, x_end=LANE_WIDTH),
            FAR_ENV,
            KEEP,
            False,
        ),
        ("a drift off the road", car(ROAD_HALF_WIDTH, x_end=0.0), FAR_ENV, DRIFT, False),
        (
            "heading within the limit",
            car(0.0, heading=MAX_ACCEPTED_HEADING - 0.01),
            FAR_ENV,
            KEEP,
            True,
        ),
        (
            "heading beyond the limit",
            car(0.0, heading=-MAX_ACCEPTED_HEADING - 0.01),
            FAR_ENV,
            KEEP,
            False,
        ),
        (
            "other car alongside, clear",
            EGO_IN_LANE,
            car(CAR_WIDTH + MIN_CLEARANCE + 0.002),
            KEEP,
            True,
        ),
        (
            "other car alongside, too close",
            EGO_IN_LANE,
            car(CAR_WIDTH + MIN_CLEARANCE - 0.002),
            KEEP,
            False,
        ),
        ("other car on the shoulder", EGO_IN_LANE, car(-ON_SHOULDER, y0=1.0), KEEP, True),
        ("other car off the road", EGO_IN_LANE, car(-ROAD_HALF_WIDTH, y0=1.0), KEEP, False),
        (
            "other car turned 40 degrees",
            EGO_IN_LANE,
            car(-LANE_WIDTH, 1.0, heading=math.radians(40)),
            KEEP,
            True,
        ),
        (
            "other car turned 50 degrees",
            EGO_IN_LANE,
            car(-LANE_WIDTH, 1.0, heading=math.radians(50)),
            KEEP,
            False,
        ),
    ],
)
def test_acceptance_checks_one_at_a_time(name, ego, env, manoeuvre, ok):
    assert acceptable(ego[None], env[None], np.array([manoeuvre])).tolist() == [ok], name


def test_acceptance_is_per_segment_in_a_batch():
    ego = np.stack([EGO_IN_LANE, car(EDGE_OF_ASPHALT + 0.01), EGO_IN_LANE])
    env = np.stack([FAR_ENV, FAR_ENV, car(0.0, y0=0.05)])
    assert acceptable(ego, env, np.array([KEEP, KEEP, KEEP])).tolist() == [True, False, False]


@pytest.mark.parametrize("s", [1, 2, 3])
def test_descendants_match_the_heap_parent_relation(s):
    below = descendants(s)
    nodes = n_nodes(s)
    assert below.shape == (nodes, nodes)
    for p in range(nodes):
        for n in range(nodes):
            m, is_below = n, n == p
            while m > 0 and not is_below:
                m = parent(m)
                is_below = m == p
            assert below[p, n] == is_below
    # Every node has 2^(s + 1 − level) − 1 nodes in its subtree, itself included.
    assert below[0].sum() == nodes and below[nodes - 1].sum() == 1


@pytest.mark.parametrize("s", [1, 2, 3])
def test_empty_forest_shapes_and_depth(s):
    scen = sample_scenarios(4, np.random.default_rng(0))
    forest = Forest.empty(scen, s)
    assert forest.subqueries == s
    assert forest.controls.shape == (4, n_nodes(s), INTERVALS, 2)
    assert forest.manoeuvre.shape == (4, n_nodes(s)) and forest.manoeuvre.dtype == np.int8
    assert forest.raw.shape == (4, n_nodes(s), 5)


@pytest.fixture(scope="module")
def grown():
    rng = np.random.default_rng(3)
    scen = sample_scenarios(6, rng)
    forest = Forest.empty(scen, 2)
    failed = grow(forest, np.ones((6, 7), dtype=bool), rng, 0.05)
    return forest, failed


def test_grown_forest_equals_its_resimulation(grown):
    forest, failed = grown
    ok = ~failed
    assert ok.sum() >= 4  # most scenarios can be filled at once
    rows = np.flatnonzero(ok)
    tree = simulate_tree(forest.scen.take(rows), forest.controls[rows].copy(), 2, keep_states=True)
    np.testing.assert_allclose(tree.raw, forest.raw[rows], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tree.ego_end, forest.ego_end[rows], rtol=0, atol=1e-12)
    np.testing.assert_allclose(tree.env_end, forest.env_end[rows], rtol=0, atol=1e-12)
    # Every stored segment passes the builder's checks.
    for i, q in enumerate(rows):
        assert acceptable(tree.ego_states[i], tree.env_states[i], forest.manoeuvre[q]).all()
    assert np.all(np.abs(forest.controls[rows]) <= 1.0)


def test_regrowing_a_subtree_leaves_the_other_nodes_alone(grown):
    forest, failed = grown
    q = int(np.flatnonzero(~failed)[0])
    before = {name: getattr(forest, name).copy() for name in ("controls", "raw", "manoeuvre")}
    mask = np.zeros((len(forest.scen), 7), dtype=bool)
    mask[q] = descendants(2)[1]  # node 1 (q1A) and its options 3, 4
    rng = np.random.default_rng(99)
    again = grow(forest, mask, rng, 0.05)
    assert not again[q]
    untouched = [0, 2, 5, 6]
    for name, old in before.items():
        new = getattr(forest, name)
        np.testing.assert_array_equal(np.delete(new, q, axis=0), np.delete(old, q, axis=0))
        np.testing.assert_array_equal(new[q, untouched], old[q, untouched])
    assert not np.array_equal(forest.controls[q, [1, 3, 4]], before["controls"][q, [1, 3, 4]])
    # The new options still start where the new q1A ends.
    tree = simulate_tree(forest.scen.take([q]), forest.controls[[q]].copy(), 2)
    np.testing.assert_allclose(tree.raw[0], forest.raw[q], atol=1e-12)


def test_level_nodes_partition_the_tree():
    nodes = [n for lvl in range(4) for n in level_nodes(lvl)]
    assert nodes == list(range(n_nodes(3)))


# --- Near-duplicates and distances -------------------------------------------------------


def test_option_distance_known_value():
    std = np.array([1.0, 2.0, 0.5])
    a, b = np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 2.0])
    assert option_distance(a, b, std) == pytest.approx(math.hypot(1.0, 2.0))
    # Symmetric and zero for identical options, batched over leading axes.
    batch = option_distance(np.stack([a, b]), np.stack([b, b]), std)
    assert batch.tolist() == pytest.approx([math.hypot(1.0, 2.0), 0.0])


def test_near_duplicate_pairs_by_hand():
    std = np.ones(2)
    raw = np.zeros((2, 7, 2))
    raw[:, 1], raw[:, 2] = [0.0, 0.0], [1.0, 0.0]  # distance 1
    raw[:, 3], raw[:, 4] = [0.0, 0.0], [0.3, 0.4]  # distance 0.5
    raw[:, 5], raw[:, 6] = [0.0, 0.0], [0.0, 0.1]  # distance 0.1
    raw[1, 6] = [0.0, 2.0]
    bad = near_duplicate_pairs(raw, std, 0.5)
    assert bad.tolist() == [[False, False, True], [False, False, False]]
    assert near_duplicate_pairs(raw, std, 0.51).tolist() == [
        [False, True, True],
        [False, True, False],
    ]


# --- Checksums and refused files ----------------------------------------------------------


def test_content_checksum_depends_on_every_part():
    arrays = {"a": np.arange(4, dtype=np.int64), "b": np.ones((2, 2))}
    meta = {"format": "x", "version": 1}
    base = content_checksum(arrays, meta)
    assert base == content_checksum(dict(reversed(list(arrays.items()))), dict(meta))
    variants = [
        ({"a": np.arange(4, dtype=np.int32), "b": arrays["b"]}, meta),  # dtype
        ({"a": arrays["a"].reshape(2, 2), "b": arrays["b"]}, meta),  # shape
        ({"c": arrays["a"], "b": arrays["b"]}, meta),  # name
        ({"a": arrays["a"], "b": arrays["b"] * 2}, meta),  # bytes
        (arrays, {"format": "x", "version": 2}),  # metadata
    ]
    sums = {content_checksum(a, m) for a, m in variants}
    assert len(sums) == len(variants) and base not in sums
    assert len(base) == 64 and set(base) <= set("0123456789abcdef")


def _rewrite(src, dst, **changes):
    """Copy a database file, replacing arrays or metadata and re-signing it consistently."""
    with np.load(src, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in querydb._ARRAYS}
        meta = json.loads(str(npz["metadata"]))
    meta.update(changes.pop("meta", {}))
    arrays.update(changes)
    checksum = content_checksum(arrays, meta)
    np.savez(dst, **arrays, metadata=np.array(json.dumps(meta)), checksum=np.array(checksum))


@pytest.fixture(scope="module")
def saved(small_db, tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "q.npz"
    small_db.save(path)
    return path


def test_a_consistently_signed_file_of_other_constants_is_refused(saved, tmp_path):
    bad = tmp_path / "lanes.npz"
    _rewrite(saved, bad, meta={"lane_width": 0.2})
    with pytest.raises(QueryDatabaseError, match="other driving-world constants or features"):
        QueryDatabase.load(bad)
    ok = tmp_path / "same.npz"
    _rewrite(saved, ok)
    assert QueryDatabase.load(ok).checksum == QueryDatabase.load(saved).checksum


def test_a_file_with_other_family_names_is_refused(saved, tmp_path):
    bad = tmp_path / "names.npz"
    _rewrite(saved, bad, meta={"families": list(reversed(FAMILIES))})
    with pytest.raises(QueryDatabaseError, match="other driving-world constants"):
        QueryDatabase.load(bad)


@pytest.mark.parametrize("metadata", ['["not", "a", "dict"]', '{"format": "other"}'])
def test_metadata_of_another_format_is_refused(tmp_path, metadata):
    path = tmp_path / "other.npz"
    np.savez(path, metadata=np.array(metadata), checksum=np.array("0"))
    with pytest.raises(QueryDatabaseError, match=f"not a query database file \\({FILE_FORMAT}\\)"):
        QueryDatabase.load(path)


def test_a_file_missing_an_array_is_unreadable(saved, tmp_path):
    with np.load(saved, allow_pickle=False) as npz:
        keep = {k: npz[k] for k in npz.files if k != "controls"}
    path = tmp_path / "partial.npz"
    np.savez(path, **keep)
    with pytest.raises(QueryDatabaseError, match="unreadable query database"):
        QueryDatabase.load(path)


def test_a_missing_file_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        QueryDatabase.load(tmp_path / "nowhere.npz")


def test_the_file_records_format_version_and_settings(saved, small_db):
    with np.load(saved, allow_pickle=False) as npz:
        meta = json.loads(str(npz["metadata"]))
        assert str(npz["checksum"]) == small_db.checksum
    assert meta["format"] == FILE_FORMAT and meta["version"] == FILE_VERSION
    assert meta["subqueries"] == 2 and meta["seed"] == 11
    assert meta["manoeuvres"] == list(MANOEUVRES) and meta["families"] == list(FAMILIES)
    assert meta["steps"] == STEPS and meta["intervals"] == INTERVALS and meta["dt"] == DT


# --- Building ------------------------------------------------------------------------------


@pytest.mark.parametrize("n, s", [(0, 2), (3, 0), (-1, 1)])
def test_build_refuses_empty_databases(n, s):
    with pytest.raises(ValueError, match="need n >= 1 queries and subqueries >= 1"):
        build_query_database(n, subqueries=s)


def test_build_reports_progress_and_records_its_settings():
    messages: list[str] = []
    db = build_query_database(
        6,
        subqueries=1,
        seed=5,
        min_option_distance=0.3,
        drift_fraction=0.2,
        progress=messages.append,
    )
    assert messages[0] == "simulating 6 queries x 3 segments"
    assert all(isinstance(m, str) for m in messages)
    assert (db.seed, db.subqueries, db.min_option_distance, db.drift_fraction) == (5, 1, 0.3, 0.2)
    assert len(db) == 6 and db.n_nodes == 3
    # The settings are part of the checksum.
    other = build_query_database(
        6, subqueries=1, seed=5, min_option_distance=0.3, drift_fraction=0.0
    )
    assert other.checksum != db.checksum


def test_an_unreachable_distance_gives_up_with_a_clear_error(monkeypatch):
    monkeypatch.setattr(querydb, "MAX_REDRAW_ROUNDS", 2)
    messages: list[str] = []
    with pytest.raises(RuntimeError, match="near-duplicates remain after 2 redraw rounds"):
        build_query_database(
            3, subqueries=1, seed=0, min_option_distance=1e6, progress=messages.append
        )
    redraws = [m for m in messages if m.startswith("redraw round")]
    assert redraws == [
        "redraw round 1: 3 near-duplicate sub-queries",
        "redraw round 2: 3 near-duplicate sub-queries",
    ]


def test_database_views(small_db):
    assert list(small_db.scenario_families) == [FAMILIES[f] for f in small_db.family]
    scen = small_db.scenarios
    assert len(scen) == len(small_db)
    np.testing.assert_array_equal(scen.ego0, small_db.ego_initial)
    np.testing.assert_array_equal(scen.params, small_db.scenario_params)
    ego, env = small_db.segment_states(3, 6)
    tree = small_db.tree_states(3)
    np.testing.assert_array_equal(ego, tree.ego_states[0, 6])
    np.testing.assert_array_equal(env, tree.env_states[0, 6])
    np.testing.assert_allclose(raw_features(ego, env), small_db.raw_features[3, 6], atol=1e-12)
    with pytest.raises(IndexError, match=r"node 7 out of range \[0, 7\)"):
        small_db.segment_states(0, 7)
    with pytest.raises(IndexError, match=r"query index -1 out of range \[0, 40\)"):
        small_db.tree_states(-1)
