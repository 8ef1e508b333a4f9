"""The reverse-mode (adjoint) gradient of the planner's objective (compiled/objective.py)
against the forward-mode tangents and against central finite differences.

The objective is piecewise smooth: E's control law clips its steer and acceleration and
takes maxima (merged, safe speed, excess), the footprint clearance is a max over four
separating axes and |·| enters the penalty. Both exact modes take the same one-sided
derivative at a kink, so they agree everywhere (to rounding); a finite difference that
straddles a kink does not, so the finite-difference checks skip the candidates whose left and
right one-sided differences disagree (a kink within ±h), and require most to be smooth.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.driving.compiled.batch import BatchObjective
from app.driving.compiled.objective import objective_and_gradient
from app.driving.compiled.world import (
    _FIVE_CENTRES,
    _SEP_FAR2,
    HEADING_SOFT,
    ROAD_SOFT,
    SEPARATION_SOFT,
    _env_control,
    _road_and_lane,
    _separation,
    segment_plans,
    simulate_segments,
)
from app.driving.dynamics import INTERVALS, STEPS
from app.driving.features import raw_features
from app.driving.reference import feasibility
from app.driving.scenarios import FAMILIES
from tests.driving.helpers import jittered_starts, random_controls

H = 1e-6


def _cases(seed: int, n: int):
    """n candidates over every family: jittered starts (E near the ego, so the overlap and
    reaction branches are reached), half uniform and half smooth controls, random weights
    and scalings."""
    rng = np.random.default_rng(seed)
    scen, ego0, env0 = jittered_starts(rng, n)
    plans = segment_plans(env0, ego0, scen.family, scen.params)
    u = random_controls(rng, n).reshape(n, 2 * INTERVALS)
    mean, std = rng.uniform(0.0, 1.0, (n, 5)), rng.uniform(0.003, 0.5, (n, 5))
    A = rng.normal(size=(n, 5)) / std
    offsets = np.sum(A * mean, axis=1)
    return scen, ego0, env0, plans, u, A, offsets


def _f(u, ego0, env0, plan, A, offset, rho, fixed=None, gradient="adjoint"):
    return objective_and_gradient(u, ego0, env0, plan, A, offset, rho, fixed, gradient)


def _fd(fun, u):
    """Central differences, and whether the objective is smooth within ±H on every axis
    (left and right one-sided differences agree)."""
    f0 = fun(u)
    central, smooth = np.empty(len(u)), True
    for k in range(len(u)):
        e = np.zeros(len(u))
        e[k] = H
        fp, fm = fun(u + e), fun(u - e)
        central[k] = (fp - fm) / (2 * H)
        right, left = (fp - f0) / H, (f0 - fm) / H
        smooth &= abs(right - left) <= 1e-3 * max(1.0, abs(central[k]))
    return central, smooth


@pytest.mark.parametrize("rho", [0.0, 50.0])
def test_adjoint_equals_forward_mode(rho):
    """Over 400 candidates of every family, with and without the feasibility penalty, the
    adjoint's value is the forward mode's and its gradient equals the tangents' to rounding
    (also at kinks: the same one-sided branch)."""
    scen, ego0, env0, plans, u, A, offsets = _cases(10 + int(rho), 400)
    assert set(scen.family) == set(range(len(FAMILIES)))
    worst = 0.0
    for i in range(len(u)):
        args = (u[i], ego0[i], env0[i], plans[i], A[i], offsets[i], rho)
        fa, ga = _f(*args)
        ff, gf = _f(*args, gradient="forward")
        assert fa == pytest.approx(ff, rel=1e-12, abs=1e-12)
        worst = max(worst, float(np.max(np.abs(ga - gf)) / max(1.0, np.max(np.abs(gf)))))
    assert worst < 1e-11


def test_adjoint_equals_forward_mode_with_a_fixed_environment():
    rng = np.random.default_rng(11)
    for _ in range(50):
        ego0 = np.array([rng.uniform(-0.2, 0.2), 0.0, np.pi / 2 + rng.normal(0, 0.1), 0.5])
        fixed = np.tile([rng.uniform(-0.3, 0.3), 0.3, np.pi / 2, 0.3], (STEPS + 1, 1))
        fixed[:, 1] += rng.uniform(0.0, 0.05) * np.arange(STEPS + 1)
        A = rng.normal(size=5) * 5
        u = rng.uniform(-1, 1, 10)
        args = (u, ego0, fixed[0], np.zeros(11), A, 0.1, 50.0, fixed)
        fa, ga = _f(*args)
        ff, gf = _f(*args, gradient="forward")
        assert fa == pytest.approx(ff, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(ga, gf, rtol=1e-11, atol=1e-11 * max(1.0, np.abs(gf).max()))


@pytest.mark.parametrize("rho", [0.0, 50.0])
def test_adjoint_equals_central_differences(rho):
    """The adjoint gradient equals central differences of J (h = 1e-6) on every candidate
    whose objective is smooth within ±h; at least 80% of 120 random ones are."""
    scen, ego0, env0, plans, u, A, offsets = _cases(20 + int(rho), 120)
    smooth_count = 0
    for i in range(len(u)):
        fixed = (ego0[i], env0[i], plans[i], A[i], offsets[i], rho)
        f, g = _f(u[i], *fixed)
        central, smooth = _fd(lambda x, fixed=fixed: _f(x, *fixed)[0], u[i])
        if smooth:
            smooth_count += 1
            np.testing.assert_allclose(
                g, central, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(central).max())
            )
    assert smooth_count >= 0.8 * len(u)


def test_the_checked_candidates_reach_every_branch():
    """The candidates of the tests above reach the branches that matter: E's steer and
    acceleration clipped and free (a row of E's control Jacobian is 0 exactly when its
    control is clipped), the road and heading penalties and the overlap penalty active."""
    scen, ego0, env0, plans, u, A, offsets = _cases(70, 400)
    ego, env = simulate_segments(ego0, u.reshape(-1, INTERVALS, 2), env0, scen.family,
                                   scen.params)  # fmt: skip
    steer_clipped = steer_free = accel_clipped = accel_free = 0
    J = np.empty((2, 8))
    for i in range(0, len(u), 4):
        for t in range(STEPS):
            z = np.concatenate([env[i, t], ego[i, t]])
            cs = np.array([np.cos(z[2]), np.sin(z[2]), np.cos(z[6]), np.sin(z[6])])
            steer, accel = _env_control(plans[i], z, cs, True, J)
            steer_clipped += abs(steer) == 1.0
            steer_free += abs(steer) < 1.0 and np.any(J[0] != 0)
            accel_clipped += abs(accel) == 1.0
            accel_free += abs(accel) < 1.0 and np.any(J[1] != 0)
    assert min(steer_clipped, steer_free, accel_clipped, accel_free) > 20
    theta = ego[..., 2]
    reach = np.abs(ego[..., 0]) + 0.075 * np.abs(np.cos(theta)) + 0.0375 * np.abs(np.sin(theta))
    assert np.mean(np.any(reach > ROAD_SOFT, axis=1)) > 0.1
    assert np.mean(np.any(np.abs(theta - np.pi / 2) > HEADING_SOFT, axis=1)) > 0.1
    sep = np.array([[_clearance(np.concatenate([n, e])) for n, e in zip(env[i], ego[i],
                     strict=True)] for i in range(0, len(u), 4)])  # fmt: skip
    assert np.mean(np.any(sep < SEPARATION_SOFT, axis=1)) > 0.05


def _clearance(z: np.ndarray) -> float:
    cs = np.array([np.cos(z[2]), np.sin(z[2]), np.cos(z[6]), np.sin(z[6])])
    return _separation(z, cs, np.empty(8))


def test_far_apart_cars_skip_the_overlap_test_exactly():
    """``_feasibility`` skips the separating-axis test beyond ``_SEP_FAR2``: there the
    clearance is above ``SEPARATION_SOFT`` for every pair of headings (so the skipped
    penalty is exactly 0)."""
    rng = np.random.default_rng(12)
    n = 20000
    radius = np.sqrt(_SEP_FAR2) * (1.0 + rng.uniform(0.0, 1e-3, n))
    angle = rng.uniform(0.0, 2 * np.pi, n)
    z = np.zeros((n, 8))
    z[:, 0], z[:, 1] = radius * np.cos(angle), radius * np.sin(angle)
    z[:, 2], z[:, 6] = rng.uniform(0.0, 2 * np.pi, n), rng.uniform(0.0, 2 * np.pi, n)
    clearance = np.array([_clearance(row) for row in z])
    assert clearance.min() > SEPARATION_SOFT


def test_two_exponential_road_and_lane_sums_equal_the_features():
    """``_road_and_lane`` (two exponentials) equals the features' five-Gaussian sums and
    their derivatives, on and far off the road."""
    from app.driving.dynamics import LANE_CENTRES, ROAD_EDGES
    from app.driving.features import _gaussian_sum

    assert _FIVE_CENTRES
    x = np.concatenate([np.linspace(-2.0, 2.0, 4001), [-1.53, 1.53, 0.0, 0.34, -0.34, 5.0]])
    out = np.array([_road_and_lane(v) for v in x])
    np.testing.assert_allclose(out[:, 0], _gaussian_sum(x, ROAD_EDGES), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(out[:, 2], _gaussian_sum(x, LANE_CENTRES), rtol=1e-12, atol=1e-15)
    h = 1e-7
    for col, centres in ((1, ROAD_EDGES), (3, LANE_CENTRES)):
        fd = (_gaussian_sum(x + h, centres) - _gaussian_sum(x - h, centres)) / (2 * h)
        np.testing.assert_allclose(out[:, col], fd, atol=1e-7)


def test_objective_value_is_the_reward_of_the_numpy_world():
    """The adjoint's value is w·φ_scaled − ρ·feasibility of the numpy features."""
    scen, ego0, env0, plans, u, A, offsets = _cases(13, 60)
    ego, env = simulate_segments(ego0, u.reshape(-1, INTERVALS, 2), env0, scen.family,
                                   scen.params)  # fmt: skip
    ref = np.sum(raw_features(ego, env) * A, axis=1) - offsets - 50.0 * feasibility(ego, env)
    got = [_f(u[i], ego0[i], env0[i], plans[i], A[i], offsets[i], 50.0)[0] for i in range(60)]
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-9)


def test_unknown_gradient_mode_is_refused():
    with pytest.raises(ValueError, match="gradient"):
        objective_and_gradient(np.zeros(10), np.zeros(4), np.zeros(4), np.zeros(11),
                                 np.ones(5), 0.0, 0.0, gradient="reverse")  # fmt: skip
    with pytest.raises(ValueError, match="gradient"):
        BatchObjective(np.zeros(4), np.zeros(4), np.zeros(11), np.ones((1, 5)), np.zeros(1),
                         0.0, gradient="numeric")  # fmt: skip
