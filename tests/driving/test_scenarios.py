"""Environment-car families: sampling, collision rejection, and each behaviour."""

from __future__ import annotations

import numpy as np

from app.driving.dynamics import INTERVALS, LANE_WIDTH, in_collision, rollout
from app.driving.scenarios import (
    FAMILIES,
    MIN_FOLLOW_GAP,
    _draw,
    env_segment,
    sample_scenarios,
    side_lane,
)

L = LANE_WIDTH
UP = np.pi / 2


def _straight_ego(x: float, v: float, segments: int = 1) -> np.ndarray:
    """(1, T, 4) ego driving straight at constant speed v in lane position x."""
    return rollout(np.array([[x, 0.0, UP, v]]), np.tile([0.0, v], (1, INTERVALS * segments, 1)))


def _run(family: str, env0, params, ego) -> np.ndarray:
    f = np.array([FAMILIES.index(family)])
    return env_segment(np.array([env0], float), ego, f, np.array([params], float))[0]


def test_at_least_four_families_balanced():
    assert len(FAMILIES) >= 4
    scen = sample_scenarios(103, np.random.default_rng(0))
    counts = np.bincount(scen.family, minlength=len(FAMILIES))
    assert counts.min() >= 103 // len(FAMILIES) and counts.max() <= 103 // len(FAMILIES) + 1


def test_colliding_starts_are_rejected():
    family = np.arange(2000) % len(FAMILIES)
    raw = _draw(family, np.random.default_rng(1))
    assert in_collision(raw.ego0, raw.env0).any()  # the ranges do reach into overlap ...
    scen = sample_scenarios(2000, np.random.default_rng(1))
    assert not in_collision(scen.ego0, scen.env0).any()  # ... and those starts are redrawn


def test_sampling_is_deterministic_for_a_generator_seed():
    a = sample_scenarios(50, np.random.default_rng(5))
    b = sample_scenarios(50, np.random.default_rng(5))
    for field in ("family", "params", "ego0", "env0"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_side_lane_mirrors_at_the_road_edge():
    np.testing.assert_array_equal(side_lane(np.array([-1, 0, 1, 1]), np.array([-1, -1, 1, -1])),
                                  [0, -1, 0, 0])  # fmt: skip


def test_cut_in_moves_into_the_ego_lane_ahead_and_brakes():
    ego = _straight_ego(0.0, 0.4)
    env = _run("cut_in", [L, -0.1, UP, 0.9], [1.0, 0.25, 0.9, 0.35], ego)
    assert abs(env[-1, 0]) < 0.01  # in the ego's lane at the end
    assert env[-1, 1] - ego[0, -1, 1] > 0.2  # ahead of the ego
    assert abs(env[-1, 3] - 0.35) < 0.01  # braked to speed_after
    assert not in_collision(ego[0], env).any()


def test_slow_leader_holds_its_lane_and_speed():
    ego = _straight_ego(0.0, 0.3)
    env = _run("slow_leader", [0.0, 0.8, UP, 0.3], [1.0, 0.0, 0.3, 0.3], ego)
    np.testing.assert_allclose(env[:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(env[:, 3], 0.3, atol=1e-9)


def test_tailgater_closes_to_its_gap_without_collision():
    ego = _straight_ego(0.0, 0.6, segments=2)
    env = _run("tailgater", [0.0, -0.6, UP, 0.6], [1.0, 0.2, 1.0, 1.0], ego)
    headway = ego[0, :, 1] - env[:, 1]
    assert abs(headway[-1] - 0.2) < 0.02
    assert headway.min() > MIN_FOLLOW_GAP - 0.01
    assert not in_collision(ego[0], env).any()


def test_yielding_car_drops_back_only_when_the_ego_merges():
    keep = _straight_ego(0.0, 0.6)
    steer = np.array([[-0.6, 0.6], [0.6, 0.6], [0.0, 0.6], [0.0, 0.6], [0.0, 0.6]])
    merge = rollout(np.array([[0.0, 0.0, UP, 0.6]]), steer[None])
    assert abs(merge[0, -1, 0] - L) < 0.05  # this ego changes into the +L lane
    env0, params = [L, 0.05, UP, 0.6], [1.0, 0.35, 0.6, 0.6]
    env_keep = _run("yielding", env0, params, keep)
    env_merge = _run("yielding", env0, params, merge)
    np.testing.assert_allclose(env_keep[:, 3], 0.6, atol=5e-3)  # cruises when not merged into
    assert env_merge[-1, 1] < env_keep[-1, 1] - 0.2  # dropped back for the merging ego
    assert env_merge[-1, 1] < merge[0, -1, 1]  # the ego is now in front of it


def test_overtaker_pulls_out_passes_and_returns():
    ego = _straight_ego(0.0, 0.4, segments=2)
    env = _run("overtaker", [0.0, -0.5, UP, 0.4], [1.0, 0.35, 0.95, 0.95], ego)
    assert env[:, 0].max() > 0.8 * L  # used the side lane (+1)
    assert abs(env[-1, 0]) < 0.03 and env[-1, 1] > ego[0, -1, 1] + 0.35
    assert not in_collision(ego[0], env).any()


def test_environment_car_is_causal():
    """E at step t must not depend on the ego after step t."""
    ego = _straight_ego(0.0, 0.5)
    other = ego.copy()
    other[0, 30:, 0] += 0.2  # change the ego's future from step 30 on
    a = _run("tailgater", [0.0, -0.4, UP, 0.5], [1.0, 0.2, 1.0, 1.0], ego)
    b = _run("tailgater", [0.0, -0.4, UP, 0.5], [1.0, 0.2, 1.0, 1.0], other)
    np.testing.assert_array_equal(a[:31], b[:31])
    assert not np.allclose(a[31:], b[31:])
