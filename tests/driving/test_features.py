"""Features: hand-computed values, bounds (property test), scaling."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from app.driving.dynamics import INTERVALS, LANE_WIDTH, rollout
from app.driving.features import (
    FEATURE_BOUNDS,
    FEATURE_NAMES,
    SIGMA,
    feature_scaling,
    raw_features,
    scale_features,
)
from app.driving.scenarios import FAMILIES, FAMILY_SPECS, env_segment

L = LANE_WIDTH
FAR_ENV = np.array([5.0, 100.0, np.pi / 2, 0.5])  # too far to contribute to proximity


def _segment(ego_rows, env_rows=None):
    ego = np.array(ego_rows, dtype=float)
    env = np.tile(FAR_ENV, (len(ego), 1)) if env_rows is None else np.array(env_rows, float)
    return dict(zip(FEATURE_NAMES, raw_features(ego, env), strict=True))


def test_feature_names_are_the_papers_five():
    assert FEATURE_NAMES == ("road_boundary", "speed", "lane_centre", "proximity", "heading")
    assert set(FEATURE_BOUNDS) == set(FEATURE_NAMES)
    assert SIGMA == L / 4


def test_road_boundary_and_lane_centre_by_hand():
    # x = σ: offsets from the edges ±2L = ±8σ are 7σ and 9σ; from the lanes −4σ, 0, 4σ:
    # 5σ, σ and 3σ. Each term is exp(−k²/2) for an offset of kσ.
    f = _segment([[SIGMA, 0.0, np.pi / 2, 1.0]])
    assert math.isclose(f["road_boundary"], math.exp(-24.5) + math.exp(-40.5), rel_tol=1e-12)
    expected_lane = math.exp(-12.5) + math.exp(-0.5) + math.exp(-4.5)
    assert math.isclose(f["lane_centre"], expected_lane, rel_tol=1e-12)
    # On the right edge x = 2L: road term 1 + exp(−(16)²/2); lane terms at 4σ, 8σ, 12σ.
    g = _segment([[2 * L, 0.0, np.pi / 2, 1.0]])
    assert math.isclose(g["road_boundary"], 1.0 + math.exp(-128.0), rel_tol=1e-12)
    assert math.isclose(g["lane_centre"], math.exp(-8) + math.exp(-32) + math.exp(-72))


def test_speed_and_heading_are_means_over_states():
    f = _segment([[0.0, 0.0, np.pi / 3, 0.5], [0.0, 0.1, np.pi / 2, -0.2]])
    assert math.isclose(f["speed"], (0.25 + 1.44) / 2, rel_tol=1e-12)
    assert math.isclose(f["heading"], (math.sqrt(3) / 2 + 1.0) / 2, rel_tol=1e-12)


def test_proximity_uses_the_environment_cars_heading_frame():
    # E at the origin facing +y: an ego 0.07 ahead and 0.03 to its left/right is at
    # d_h = 0.07, d_w = ∓0.03, so proximity = exp(−½(1 + 1)) = e^−1.
    env = [[0.0, 0.0, np.pi / 2, 0.5]]
    assert math.isclose(_segment([[0.03, 0.07, 0.0, 0.5]], env)["proximity"], math.exp(-1))
    # Same lateral offset 0.07 across E's heading is much further in its frame: d_w = 0.07.
    side = _segment([[0.07, 0.0, np.pi / 2, 0.5]], env)["proximity"]
    assert math.isclose(side, math.exp(-0.5 * (0.07 / 0.03) ** 2), rel_tol=1e-12)
    # E facing +x: now 0.07 along x is along its heading.
    ahead = _segment([[0.07, 0.0, np.pi / 2, 0.5]], [[0.0, 0.0, 0.0, 0.5]])["proximity"]
    assert math.isclose(ahead, math.exp(-0.5), rel_tol=1e-12)
    # Mean over two states: coincident (1) and far (≈0).
    two = _segment([[0, 0, 1, 0], [1, 0, 1, 0]], [[0, 0, 1, 0], [0, 0, 1, 0]])["proximity"]
    assert math.isclose(two, 0.5, rel_tol=1e-12)


def test_bounds_of_the_gaussian_features_are_their_suprema():
    x = np.linspace(-1.0, 1.0, 400_001)
    ego = np.stack([x, np.zeros_like(x), np.full_like(x, np.pi / 2), np.ones_like(x)], -1)
    per_state = raw_features(ego[:, None], np.broadcast_to(FAR_ENV, (len(x), 1, 4)))
    for name in ("road_boundary", "lane_centre"):
        i = FEATURE_NAMES.index(name)
        hi = FEATURE_BOUNDS[name][1]
        assert per_state[:, i].max() <= hi + 1e-15
        assert per_state[:, i].max() >= hi - 1e-9  # tight: the bound is attained


@settings(max_examples=60, deadline=None)
@given(
    controls=arrays(float, (INTERVALS, 2), elements=st.floats(-1.0, 1.0)),
    x=st.floats(-0.6, 0.6),
    theta=st.floats(-np.pi, np.pi),
    v=st.floats(-1.0, 1.0),
    family=st.sampled_from(FAMILIES),
    dy=st.floats(-1.0, 1.0),
    env_lane=st.sampled_from([-1, 0, 1]),
)
def test_features_finite_and_within_bounds_for_any_controls(
    controls, x, theta, v, family, dy, env_lane
):
    ego = rollout(np.array([x, 0.0, theta, v]), controls)[None]
    spec = FAMILY_SPECS[family]
    params = np.array([[1.0, spec["gap"][1], spec["speed"][1], spec["speed"][0]]])
    env0 = np.array([[env_lane * L, dy, np.pi / 2, spec["speed"][1]]])
    env = env_segment(env0, ego, np.array([FAMILIES.index(family)]), params)
    assert np.all(np.isfinite(env))
    phi = raw_features(ego, env)[0]
    assert np.all(np.isfinite(phi))
    for name, value in zip(FEATURE_NAMES, phi, strict=True):
        lo, hi = FEATURE_BOUNDS[name]
        assert lo - 1e-12 <= value <= hi + 1e-12, (name, value)
    assert np.all(np.abs(ego[..., 3]) <= 1.0 + 1e-12)  # the premise of the speed bound


def test_feature_scaling_standardises_each_feature():
    rng = np.random.default_rng(2)
    raw = rng.normal([1, 2, 3, 4, 5], [0.1, 1, 2, 3, 0], size=(50, 7, 5))
    mean, std = feature_scaling(raw)
    np.testing.assert_allclose(mean, raw.reshape(-1, 5).mean(0))
    assert std[4] == 1.0  # a constant feature is left unscaled rather than divided by 0
    scaled = scale_features(raw, mean, std)
    np.testing.assert_allclose(scaled.reshape(-1, 5)[:, :4].mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(scaled.reshape(-1, 5)[:, :4].std(0), 1, atol=1e-12)
