"""Dynamics: Euler unicycle with friction, rollouts, collision test."""

from __future__ import annotations

import numpy as np
import pytest

from app.driving.dynamics import (
    CAR_LENGTH,
    CAR_WIDTH,
    DT,
    INTERVALS,
    LANE_WIDTH,
    STEPS,
    in_collision,
    nearest_lane,
    rollout,
    step,
)


def test_constants_match_the_design():
    assert (DT, STEPS, INTERVALS, LANE_WIDTH) == (0.1, 50, 5, 0.17)
    assert (CAR_LENGTH, CAR_WIDTH) == (0.15, 0.075)


@pytest.mark.parametrize("c", [-0.5, 0.3, 1.0])
def test_constant_accel_converges_to_speed_c(c):
    state0 = np.array([0.0, 0.0, np.pi / 2, 0.8])
    controls = np.tile([0.0, c], (40, 1))  # 40 intervals = 40 s
    states = rollout(state0, controls)
    v = states[:, 3]
    # Euler on v' = c − v gives v_t = c + (v_0 − c)·0.9^t exactly (up to rounding).
    t = np.arange(len(v))
    np.testing.assert_allclose(v, c + (0.8 - c) * (1 - DT) ** t, atol=1e-12)
    assert abs(v[-1] - c) < 1e-6
    assert np.all(np.diff(v[:100]) * np.sign(c - 0.8) > 0)  # monotone towards c
    assert np.all(np.diff(v) * np.sign(c - 0.8) >= 0)


def test_zero_steer_drives_straight_along_plus_y():
    state0 = np.array([0.17, 1.0, np.pi / 2, 0.5])
    states = rollout(state0, np.tile([0.0, 0.7], (INTERVALS, 1)))
    np.testing.assert_allclose(states[:, 0], 0.17, atol=1e-12)
    np.testing.assert_array_equal(states[:, 2], np.pi / 2)
    assert np.all(np.diff(states[:, 1]) > 0)
    # y advances by DT·v per step.
    np.testing.assert_allclose(np.diff(states[:, 1]), DT * states[:-1, 3], atol=1e-12)


def test_rollout_shapes_first_row_and_agreement_with_step():
    rng = np.random.default_rng(0)
    state0 = rng.uniform(-1, 1, size=(3, 2, 4))
    controls = rng.uniform(-1, 1, size=(3, 2, INTERVALS, 2))
    states = rollout(state0, controls)
    assert states.shape == (3, 2, STEPS + 1, 4)
    np.testing.assert_array_equal(states[..., 0, :], state0)
    s = state0
    for t in range(STEPS):
        s = step(s, controls[..., t // (STEPS // INTERVALS), :])
        np.testing.assert_allclose(states[..., t + 1, :], s, atol=1e-14)


def test_rollout_broadcasts_one_state_over_many_controls():
    controls = np.random.default_rng(1).uniform(-1, 1, size=(7, INTERVALS, 2))
    states = rollout(np.array([0.0, 0.0, np.pi / 2, 0.5]), controls)
    assert states.shape == (7, STEPS + 1, 4)
    np.testing.assert_array_equal(
        states[3], rollout(np.array([0.0, 0.0, np.pi / 2, 0.5]), controls[3])
    )


def test_steering_turns_left_for_positive_steer():
    states = rollout(np.array([0.0, 0.0, np.pi / 2, 1.0]), np.tile([1.0, 1.0], (INTERVALS, 1)))
    assert states[-1, 2] > np.pi / 2 and states[10, 0] < 0  # θ grows: the car drifts to −x


def test_nearest_lane():
    np.testing.assert_array_equal(nearest_lane([-0.5, -0.1, 0.05, 0.09, 0.3]), [-1, -1, 0, 1, 1])


def test_collision_of_aligned_and_rotated_cars():
    up = np.pi / 2
    a = np.array([0.0, 0.0, up, 0.5])
    cases = {
        (0.0, 0.149, up): True,  # bumper to bumper, just overlapping
        (0.0, 0.151, up): False,
        (0.074, 0.0, up): True,  # side by side
        (0.076, 0.0, up): False,
        (0.17, 0.0, up): False,  # neighbouring lane
        (0.11, 0.0, 0.0): True,  # crosswise: half length + half width = 0.1125
        (0.115, 0.0, 0.0): False,
    }
    for (dx, dy, theta), expected in cases.items():
        b = np.array([dx, dy, theta, 0.5])
        assert bool(in_collision(a, b)) is expected, (dx, dy, theta)
        assert bool(in_collision(b, a)) is expected  # symmetric
    many = np.array([[0.0, 0.1, up, 0], [0.3, 0.0, up, 0]])
    np.testing.assert_array_equal(in_collision(a, many), [True, False])
