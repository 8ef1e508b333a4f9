"""Property and known-answer tests of the driving world's building blocks: car geometry
(app.driving.dynamics), features, the query tree's sampler hook, scenarios and the manoeuvre
references of app.driving.sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.driving.dynamics import (
    CAR_LENGTH,
    CAR_WIDTH,
    DT,
    INTERVALS,
    LANE_WIDTH,
    STEPS,
    footprint_corners,
    footprint_gap,
    in_collision,
    lateral_extent,
    rollout,
    step,
)
from app.driving.features import (
    FEATURE_BOUNDS,
    FEATURE_NAMES,
    MIN_STD,
    PROXIMITY_ACROSS,
    PROXIMITY_ALONG,
    feature_scaling,
    proximity,
    raw_features,
    scale_features,
    state_features,
)
from app.driving.sampling import MANOEUVRES, Plan, _ease, make_plan, quantise
from app.driving.scenarios import (
    FAMILIES,
    START_CLEARANCE,
    draw_scenarios,
    sample_scenarios,
    side_lane,
)
from app.driving.tree import simulate_tree

angles = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
coords = st.floats(-1.0, 1.0, allow_nan=False)

# --- Car geometry -------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(x=coords, y=coords, theta=angles)
def test_footprint_corners_form_the_car_rectangle(x, y, theta):
    c = footprint_corners(np.array([x, y, theta, 0.3]))
    assert c.shape == (4, 2)
    edges = np.roll(c, -1, axis=0) - c
    lengths = np.linalg.norm(edges, axis=1)
    np.testing.assert_allclose(sorted(lengths), [CAR_WIDTH] * 2 + [CAR_LENGTH] * 2, atol=1e-12)
    # Right angles, centred on (x, y), and the first edge across the heading.
    np.testing.assert_allclose(np.sum(edges * np.roll(edges, -1, axis=0), axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(c.mean(axis=0), [x, y], atol=1e-12)
    # The lateral extent is the corners' largest |Δx|.
    assert np.abs(c[:, 0] - x).max() == pytest.approx(float(lateral_extent(theta)), abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    a=st.tuples(coords, coords, angles),
    b=st.tuples(coords, coords, angles),
)
def test_collision_and_gap_are_symmetric_and_consistent(a, b):
    sa, sb = np.array([*a, 0.0]), np.array([*b, 0.0])
    hit = bool(in_collision(sa, sb))
    assert hit == bool(in_collision(sb, sa))
    gap = float(footprint_gap(sa, sb))
    assert gap == pytest.approx(float(footprint_gap(sb, sa)), abs=1e-12)
    assert (gap == 0.0) == hit
    # The gap never exceeds the centre distance less the two inscribed radii, nor is it below
    # the centre distance less the two circumscribed radii.
    centre = math.hypot(a[0] - b[0], a[1] - b[1])
    assert gap <= max(centre - CAR_WIDTH, 0.0) + 1e-12
    assert gap >= centre - math.hypot(CAR_LENGTH, CAR_WIDTH) - 1e-12


def test_gap_of_aligned_cars_by_hand():
    up = np.pi / 2
    a = np.array([0.0, 0.0, up, 0.0])
    assert footprint_gap(a, np.array([0.0, 0.4, up, 0.0])) == pytest.approx(0.4 - CAR_LENGTH)
    assert footprint_gap(a, np.array([0.2, 0.0, up, 0.0])) == pytest.approx(0.2 - CAR_WIDTH)
    # Diagonal neighbours: corner to corner.
    d = footprint_gap(a, np.array([0.2, 0.4, up, 0.0]))
    assert d == pytest.approx(math.hypot(0.2 - CAR_WIDTH, 0.4 - CAR_LENGTH))


@settings(max_examples=30, deadline=None)
@given(
    v0=st.floats(-1.0, 1.0),
    seed=st.integers(0, 10_000),
)
def test_speed_stays_within_one_for_bounded_controls(v0, seed):
    """v ← 0.9 v + 0.1 u_a is a convex combination: |v| ≤ 1 holds along every trajectory."""
    controls = np.random.default_rng(seed).uniform(-1, 1, size=(INTERVALS, 2))
    states = rollout(np.array([0.0, 0.0, np.pi / 2, v0]), controls)
    assert np.all(np.abs(states[:, 3]) <= 1.0 + 1e-12)
    # Straight-line distance covered is at most the time times the top speed.
    assert np.hypot(*(states[-1, :2] - states[0, :2])) <= STEPS * DT + 1e-12


def test_one_step_by_hand():
    s = step(np.array([0.1, 0.2, 0.0, 0.5]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(s, [0.1 + DT * 0.5, 0.2, DT * 0.5, 0.5 + DT * 0.5])
    # Batched states broadcast against one control.
    batch = step(np.zeros((3, 4)), np.array([0.0, 1.0]))
    np.testing.assert_allclose(batch[:, 3], DT)


# --- Features -----------------------------------------------------------------------------


def test_proximity_by_hand_and_its_frame():
    env = np.array([0.0, 0.0, 0.0, 0.5])  # heading +x: along = x, across = y
    assert proximity(env, env) == 1.0
    along = proximity(np.array([PROXIMITY_ALONG, 0.0, 0.0, 0.0]), env)
    across = proximity(np.array([0.0, PROXIMITY_ACROSS, 0.0, 0.0]), env)
    assert along == pytest.approx(math.exp(-0.5)) and across == pytest.approx(math.exp(-0.5))
    # Turning the environment car by 90° swaps the axes.
    turned = np.array([0.0, 0.0, np.pi / 2, 0.5])
    assert proximity(np.array([0.0, PROXIMITY_ALONG, 0.0, 0.0]), turned) == pytest.approx(
        math.exp(-0.5)
    )


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_features_stay_within_their_bounds_for_random_states(seed):
    rng = np.random.default_rng(seed)
    ego = np.column_stack(
        [
            rng.uniform(-0.5, 0.5, 20),
            rng.uniform(-2, 2, 20),
            rng.uniform(0, 7, 20),
            rng.uniform(-1, 1, 20),
        ]
    )
    env = np.column_stack(
        [
            rng.uniform(-0.5, 0.5, 20),
            rng.uniform(-2, 2, 20),
            rng.uniform(0, 7, 20),
            rng.uniform(-1, 1, 20),
        ]
    )
    per_state = state_features(ego, env)
    assert per_state.shape == (20, 5)
    for i, name in enumerate(FEATURE_NAMES):
        lo, hi = FEATURE_BOUNDS[name]
        assert np.all(per_state[:, i] >= lo - 1e-12) and np.all(per_state[:, i] <= hi + 1e-12)
    np.testing.assert_allclose(raw_features(ego, env), per_state.mean(axis=0))


def test_feature_scaling_keeps_constant_features_unscaled():
    raw = np.zeros((4, 3, 5))
    raw[..., 0] = np.arange(12.0).reshape(4, 3)
    raw[..., 1] = 7.0  # constant: std 0
    mean, std = feature_scaling(raw)
    assert mean[1] == 7.0 and std[1] == 1.0 and MIN_STD < 1.0
    assert std[0] == pytest.approx(np.arange(12.0).std())
    scaled = scale_features(raw, mean, std)
    np.testing.assert_allclose(scaled[..., 1], 0.0)
    np.testing.assert_allclose(scaled.reshape(-1, 5)[:, 0].mean(), 0.0, atol=1e-12)
    np.testing.assert_allclose(scaled.reshape(-1, 5)[:, 0].std(), 1.0)


# --- The tree's sampler hook --------------------------------------------------------------


def test_sampler_hook_fills_each_level_from_its_start_states():
    rng = np.random.default_rng(4)
    scen = sample_scenarios(3, rng)
    controls = np.zeros((3, 7, INTERVALS, 2))
    seen: list[np.ndarray] = []

    def sampler(starts: np.ndarray) -> np.ndarray:
        seen.append(starts.copy())
        # Steer by the start's lateral position, so every node gets its own controls.
        out = np.zeros((len(starts), INTERVALS, 2))
        out[..., 0] = -np.clip(starts[:, None, 0] * 3, -1, 1)
        out[..., 1] = 0.5
        return out

    tree = simulate_tree(scen, controls, 2, sampler=sampler)
    assert [s.shape for s in seen] == [(3, 4), (6, 4), (12, 4)]
    np.testing.assert_array_equal(seen[0], scen.ego0)
    # Level 1 starts where q0 ends, query-major (each query's two options in turn).
    np.testing.assert_array_equal(seen[1], np.repeat(tree.ego_end[:, 0], 2, axis=0))
    np.testing.assert_array_equal(seen[2][:4], np.repeat(tree.ego_end[0, 1:3], 2, axis=0))
    assert np.all(controls[..., 1] == 0.5)  # filled in place
    # The same controls, given directly, give the same tree.
    again = simulate_tree(scen, controls.copy(), 2, keep_states=True)
    np.testing.assert_array_equal(again.raw, tree.raw)
    np.testing.assert_array_equal(again.ego_end, tree.ego_end)
    assert tree.ego_states is None and tree.env_states is None
    np.testing.assert_array_equal(again.ego_states[:, :, -1], tree.ego_end)


# --- Scenarios ----------------------------------------------------------------------------


def test_side_lane_mirrors_at_both_edges():
    lanes = np.array([-1, -1, 0, 0, 1, 1])
    sides = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
    assert side_lane(lanes, sides).tolist() == [0, 0, -1, 1, 0, 0]
    assert side_lane(np.array([0]), np.array([0.0])).tolist() == [1]  # side 0 counts as +1


def test_drawn_scenarios_keep_their_families_and_a_clear_start():
    rng = np.random.default_rng(6)
    family = np.array([0, 0, 1, 2, 3, 4, 4, 4])
    scen = draw_scenarios(family, rng)
    assert scen.family.tolist() == family.tolist() and scen.family.dtype == np.int8
    assert np.all(footprint_gap(scen.ego0, scen.env0) >= START_CLEARANCE)
    assert np.all(scen.ego0[:, 1] == 0.0)
    assert np.all(np.isin(np.round(scen.env0[:, 0] / LANE_WIDTH), [-1, 0, 1]))
    part = scen.take(np.array([2, 5]))
    assert len(part) == 2 and part.family.tolist() == [1, 4]
    np.testing.assert_array_equal(part.params, scen.params[[2, 5]])


def test_sampled_families_are_balanced_for_any_count():
    for n in (1, 4, 5, 11, 23):
        scen = sample_scenarios(n, np.random.default_rng(n))
        counts = np.bincount(scen.family, minlength=len(FAMILIES))
        assert counts.sum() == n and counts.max() - counts.min() <= 1


# --- Manoeuvre references -----------------------------------------------------------------


def test_ease_is_a_smoothstep():
    u = np.array([-1.0, 0.0, 0.25, 0.5, 0.75, 1.0, 2.0])
    e = _ease(u)
    np.testing.assert_allclose(
        e,
        [
            0.0,
            0.0,
            0.5 - 0.5 * math.cos(math.pi / 4),
            0.5,
            0.5 + 0.5 * math.cos(math.pi / 4),
            1.0,
            1.0,
        ],
    )
    np.testing.assert_allclose(_ease(1 - u[1:6]), 1 - e[1:6], atol=1e-15)  # point symmetric


def test_quantise_rounds_to_float32_and_keeps_the_shape():
    x = np.array([[0.1, 1 / 3], [-0.7, 1.0]])
    q = quantise(x)
    assert q.dtype == np.float64 and q.shape == x.shape
    np.testing.assert_array_equal(q, x.astype(np.float32).astype(np.float64))
    np.testing.assert_array_equal(quantise(q), q)
    assert np.abs(q - x).max() < 1e-7


def test_plan_references_start_at_the_start_and_end_at_their_targets():
    rng = np.random.default_rng(2)
    m = 24
    ego0 = np.tile([0.0, 0.0, np.pi / 2, 0.5], (m, 1))
    env0 = np.tile([LANE_WIDTH, -3.0, np.pi / 2, 0.4], (m, 1))
    labels = np.array(
        [MANOEUVRES.index(n) for n in ("keep_lane", "change_lane_left", "change_lane_right")] * 8
    )
    plan = make_plan(labels, ego0, env0, rng)
    assert isinstance(plan, Plan)
    np.testing.assert_allclose(plan.x_ref(np.zeros(m)), ego0[:, 0])
    np.testing.assert_allclose(plan.v_ref(np.zeros(m)), ego0[:, 3])
    end = plan.x_ref(np.full(m, 100.0))
    np.testing.assert_allclose(end, plan.x2)
    # A lane change to the left ends about one lane to −x, to the right one lane to +x.
    left = labels == MANOEUVRES.index("change_lane_left")
    right = labels == MANOEUVRES.index("change_lane_right")
    keep = labels == MANOEUVRES.index("keep_lane")
    assert np.all(np.abs(end[left] + LANE_WIDTH) < 0.02)
    assert np.all(np.abs(end[right] - LANE_WIDTH) < 0.02)
    assert np.all(np.abs(end[keep]) < 0.02)
    assert np.all((plan.v_ref(np.full(m, 100.0)) >= 0.3) & (plan.v_ref(np.full(m, 100.0)) <= 1.0))
    # References are monotone between their start and end for a single transition.
    t = np.linspace(0, 5, 51)[None, :].repeat(m, 0)
    path = plan.x_ref(t)
    assert np.all(np.diff(path[left], axis=1) <= 1e-12)
    assert np.all(np.diff(path[right], axis=1) >= -1e-12)
