"""The query-tree builder (app.driving.builder): its acceptance checks, the forest's shape and
growth, regrowing a subtree, and the tree's levels."""

from __future__ import annotations

import math

import numpy as np
import pytest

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
from app.driving.sampling import MANOEUVRES
from app.driving.scenarios import sample_scenarios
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
