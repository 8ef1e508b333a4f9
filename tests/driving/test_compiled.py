"""The compiled world (app/driving/compiled/) against the live numpy world, its gradient,
the compiled L-BFGS-B against scipy's and the compiled contacts against the numpy checks."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from app.driving.compiled.batch import BatchObjective
from app.driving.compiled.contacts import contacts
from app.driving.compiled.objective import objective_and_gradient
from app.driving.compiled.world import (
    HEADING_SOFT,
    PLAN_FIELDS,
    ROAD_SOFT,
    _separation,
    segment_plans,
    simulate_plan,
    simulate_segments,
)
from app.driving.compiled.world import env_segment as compiled_env_segment
from app.driving.dynamics import INTERVALS, STEPS, in_collision, rollout
from app.driving.features import raw_features
from app.driving.reference import feasibility
from app.driving.scenarios import FAMILIES, env_segment, sample_scenarios
from tests.driving.helpers import jittered_starts, random_controls


def test_simulate_segments_equals_rollout_and_env_segment():
    """The compiled environment car is the live ``scenarios.env_segment`` law (any family),
    over three chained segments (later segments start from reacted states)."""
    rng = np.random.default_rng(0)
    scen, ego0, env0 = jittered_starts(rng, 1000)
    assert set(scen.family) == set(range(len(FAMILIES)))
    for _ in range(3):
        controls = random_controls(rng, len(ego0))
        ego, env = simulate_segments(ego0, controls, env0, scen.family, scen.params)
        ego_ref = rollout(ego0, controls)
        env_ref = env_segment(env0, ego_ref, scen.family, scen.params)
        np.testing.assert_allclose(ego, ego_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(env, env_ref, rtol=0, atol=1e-10)
        ego0, env0 = ego[:, -1], env[:, -1]


def test_segment_plans_take_the_live_plan_fields():
    rng = np.random.default_rng(1)
    scen = sample_scenarios(20, rng)
    plans = segment_plans(scen.env0, scen.ego0, scen.family, scen.params)
    assert plans.shape == (20, len(PLAN_FIELDS))


def _objective_reference(u, ego0, env0, family, params, w, mean, std, rho):
    ego, env = simulate_segments(ego0[None], u.reshape(1, INTERVALS, 2), env0[None],
                                   np.array([family]), params[None])  # fmt: skip
    ego_np = rollout(ego0[None], u.reshape(1, INTERVALS, 2))
    env_np = env_segment(env0[None], ego_np, np.array([family]), params[None])
    reward = ((raw_features(ego_np, env_np)[0] - mean) / std) @ w
    return reward - rho * feasibility(ego, env)[0]


@pytest.mark.parametrize("rho", [0.0, 50.0])
def test_objective_value_and_gradient(rho):
    """J equals w·φ_scaled − ρ·feasibility of the numpy rollout and features, and its
    forward-mode gradient equals central finite differences of J."""
    rng = np.random.default_rng(2)
    scen, ego0, env0 = jittered_starts(rng, 40)
    mean = rng.uniform(0.0, 1.0, 5)
    std = rng.uniform(0.03, 0.5, 5)
    plans = segment_plans(env0, ego0, scen.family, scen.params)
    for i in range(len(ego0)):
        w = rng.normal(size=5)
        A = w / std
        u = random_controls(rng, 1)[0].ravel()
        f, g = objective_and_gradient(u, ego0[i], env0[i], plans[i], A, A @ mean, rho)
        ref = _objective_reference(u, ego0[i], env0[i], scen.family[i], scen.params[i], w,
                                   mean, std, rho)  # fmt: skip
        assert f == pytest.approx(ref, abs=1e-9)
        h, fd = 1e-6, np.empty(10)
        for k in range(10):
            e = np.zeros(10)
            e[k] = h
            fp = objective_and_gradient(u + e, ego0[i], env0[i], plans[i], A, A @ mean, rho)
            fm = objective_and_gradient(u - e, ego0[i], env0[i], plans[i], A, A @ mean, rho)
            fd[k] = (fp[0] - fm[0]) / (2 * h)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_gradient_with_a_fixed_environment_trajectory():
    rng = np.random.default_rng(3)
    ego0 = np.array([0.0, 0.0, np.pi / 2, 0.5])
    fixed = np.tile([0.17, 0.4, np.pi / 2, 0.3], (STEPS + 1, 1))
    fixed[:, 1] += 0.03 * np.arange(STEPS + 1)
    A = rng.normal(size=5) * 5
    for _ in range(5):
        u = rng.uniform(-1, 1, 10)
        f, g = objective_and_gradient(u, ego0, fixed[0], np.zeros(11), A, 0.0, 50.0, fixed)
        h, fd = 1e-6, np.empty(10)
        for k in range(10):
            e = np.zeros(10)
            e[k] = h
            fp = objective_and_gradient(u + e, ego0, fixed[0], np.zeros(11), A, 0.0, 50.0, fixed)
            fm = objective_and_gradient(u - e, ego0, fixed[0], np.zeros(11), A, 0.0, 50.0, fixed)
            fd[k] = (fp[0] - fm[0]) / (2 * h)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_feasibility_terms():
    """Road: the footprint's reach beyond ROAD_SOFT; heading beyond HEADING_SOFT; overlap:
    the separating-axis clearance is ≤ 0 exactly where ``dynamics.in_collision`` says so."""
    rng = np.random.default_rng(4)
    n = 20000
    ego = np.stack([rng.uniform(-0.45, 0.45, n), rng.uniform(-0.3, 0.3, n),
                    np.pi / 2 + rng.uniform(-1.2, 1.2, n), rng.uniform(-1, 1, n)], -1)  # fmt: skip
    env = np.stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n),
                    np.pi / 2 + rng.uniform(-1.2, 1.2, n), rng.uniform(-1, 1, n)], -1)  # fmt: skip
    pen = feasibility(ego[:, None], env[:, None])
    theta = ego[:, 2]
    reach = np.abs(ego[:, 0]) + 0.075 * np.abs(np.cos(theta)) + 0.0375 * np.abs(np.sin(theta))
    heading = np.abs(theta - np.pi / 2)
    far = np.hypot(*(ego[:, :2] - env[:, :2]).T) > 0.2  # clear of E by more than the margin
    calm = far & (reach < ROAD_SOFT) & (heading < HEADING_SOFT)
    assert calm.any() and np.all(pen[calm] == 0.0)
    assert np.all(pen[reach > ROAD_SOFT + 1e-9] > 0) and np.all(pen[heading > HEADING_SOFT] > 0)
    assert np.all(pen[in_collision(ego, env)] > 0)
    z = np.concatenate([env, ego], axis=1)
    sep = np.array([_clearance(row) for row in z[:3000]])
    np.testing.assert_array_equal(sep <= 0, in_collision(ego[:3000], env[:3000]))


def _clearance(z: np.ndarray) -> float:
    cs = np.array([np.cos(z[2]), np.sin(z[2]), np.cos(z[6]), np.sin(z[6])])
    return _separation(z, cs, np.empty(8))


def test_lockstep_lbfgsb_equals_scipy_minimize(small_db):
    """The reverse-communication L-BFGS-B driver (scipy's private setulb) gives exactly what
    ``scipy.optimize.minimize(method="L-BFGS-B")`` gives on the same objective: a guard
    against a change of scipy's internals."""
    from app.driving.planner import query_start
    from app.driving.reference import _lbfgsb_lockstep

    rng = np.random.default_rng(5)
    ego_state, env = query_start(small_db, 2)
    plan = segment_plans(env.state[None], ego_state[None], [env.family], env.params[None])[0]
    W = rng.normal(size=(4, 5))
    A = W / small_db.feature_std
    offsets = A @ small_db.feature_mean
    objective = BatchObjective(ego_state, env.state, plan, A, offsets, 50.0)

    def evaluate(runs, X):
        J, G = objective(runs, X)
        return -J, -G

    starts = rng.uniform(-1, 1, size=(4, 10))
    runs = _lbfgsb_lockstep(starts, objective.minimise_rows, maxiter=100)
    for i, (x, f) in enumerate(runs.results()):
        ref = minimize(lambda x, i=i: tuple(v[0] for v in evaluate([i], x[None])), starts[i],
                       jac=True, method="L-BFGS-B", bounds=[(-1, 1)] * 10,
                       options={"maxiter": 100})  # fmt: skip
        np.testing.assert_array_equal(x, ref.x)
        assert (f, runs.nit[i]) == (ref.fun, ref.nit)  # (scipy caches repeated points)
    assert len(set(runs.nfev)) > 1  # runs of different lengths were mixed in the rounds


@pytest.mark.parametrize("rho", [0.0, 50.0])
def test_compiled_lbfgsb_reproduces_scipys_iterates(small_db, rho):
    """The compiled L-BFGS-B (``BatchObjective.minimise``: Cauchy point, subspace step,
    Moré–Thuente search, all in numba) takes scipy's steps: after 1 and 3 iterations its
    iterates, values and iteration counts equal those of scipy's routine driven in lockstep
    on the same objective and starts, to rounding; after 8 and 30, where rounding (a dense
    matrix against scipy's compact form) can send a run elsewhere, most runs still agree
    and the sum is as good. With and without the rating-clip penalty, over starts of which
    some begin far off the road (huge first gradients)."""
    from app.driving.planner import query_start
    from app.driving.reference import _lbfgsb_lockstep

    rng = np.random.default_rng(7)
    for q in (2, 6):
        ego_state, env = query_start(small_db, q)
        plan = segment_plans(env.state[None], ego_state[None], [env.family],
                               env.params[None])[0]  # fmt: skip
        A = rng.normal(size=(6, 5)) / small_db.feature_std
        objective = BatchObjective(ego_state, env.state, plan, A, A @ small_db.feature_mean,
                                     rho)  # fmt: skip
        starts = rng.uniform(-1, 1, size=(6, 10))
        for maxiter in (1, 3, 8, 30):
            X, F, stats = objective.minimise(starts, maxiter)
            runs = _lbfgsb_lockstep(starts, objective.minimise_rows, maxiter, warm_restarts=True)
            ref_x, ref_f = (np.array(v) for v in zip(*runs.results(), strict=True))
            if maxiter <= 3:  # the same steps to rounding
                np.testing.assert_allclose(F, ref_f, rtol=1e-7, atol=1e-9)
                np.testing.assert_allclose(X, ref_x, rtol=0, atol=1e-6)
                np.testing.assert_array_equal(stats[:, 0], runs.nit)
                # scipy evaluates a warm restart's start point again; the compiled one keeps it.
                assert np.all(stats[:, 1] <= runs.nfev)
                assert np.all(stats[:, 1] >= np.array(runs.nfev) - 2)
            else:  # rounding (dense matrix vs compact form) may send a run elsewhere later
                assert np.mean(np.isclose(F, ref_f, rtol=1e-6)) >= 0.5
                assert F.sum() <= ref_f.sum() + 0.01 * np.abs(ref_f).sum()
            assert np.all(np.abs(X) <= 1.0)


def test_compiled_lbfgsb_never_ends_worse_than_its_start(small_db):
    """Over many random starts and weights, every run of the compiled L-BFGS-B ends inside the
    box with an objective at least as good as at its start, and far better on average."""
    from app.driving.planner import query_start

    rng = np.random.default_rng(8)
    ego_state, env = query_start(small_db, 3)
    plan = segment_plans(env.state[None], ego_state[None], [env.family], env.params[None])[0]
    A = rng.normal(size=(40, 5)) / small_db.feature_std
    objective = BatchObjective(ego_state, env.state, plan, A, A @ small_db.feature_mean, 50.0)
    starts = rng.uniform(-1.5, 1.5, size=(40, 10))  # some outside the box: clipped first
    X, F, stats = objective.minimise(starts, 200)
    J0 = objective(np.arange(40), np.clip(starts, -1, 1))[0]
    assert np.all(np.abs(X) <= 1.0)
    assert np.all(F <= -J0 + 1e-12)
    assert np.mean(-F - J0) > 0.1 * np.mean(np.abs(J0))
    assert np.all(stats[:, 1] >= stats[:, 0] + 1) and np.all(stats[:, 0] <= 200)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def test_a_planner_run_gives_the_same_bits_from_read_only_inputs(small_db):
    """The fast-math kernels round by how numba types their inputs (a read-only array is
    another specialisation), and a long L-BFGS-B run amplifies that: the server plans from
    the query database's read-only arrays, a planner process from unpickled writeable copies,
    and both must store the same rating clips (CI caught them differing). Every run, value
    and gradient is bit-for-bit the same whichever kind of array the caller passes."""
    from app.driving.planner import query_start

    rng = np.random.default_rng(11)
    for q in (1, 4, 9):
        ego_state, env = query_start(small_db, q)
        plan = segment_plans(env.state[None], ego_state[None], [env.family],
                               env.params[None])[0]  # fmt: skip
        A = rng.normal(size=(5, 5)) / small_db.feature_std
        offsets = A @ small_db.feature_mean
        starts = rng.uniform(-1, 1, size=(5, 10))
        args = (ego_state, env.state, plan, A, offsets)
        plain = BatchObjective(*(np.array(a, dtype=float) for a in args), 50.0)
        frozen = BatchObjective(*(_frozen(a) for a in args), 50.0)
        X, F, stats = plain.minimise(starts, 200)
        Xf, Ff, statsf = frozen.minimise(_frozen(starts), 200)
        np.testing.assert_array_equal(X, Xf)
        np.testing.assert_array_equal(F, Ff)
        np.testing.assert_array_equal(stats, statsf)
        for one, other in zip(plain(np.arange(5), starts), frozen(np.arange(5), _frozen(starts)),
                              strict=True):  # fmt: skip
            np.testing.assert_array_equal(one, other)
        value, grad = objective_and_gradient(starts[0], *args[:3], A[0], offsets[0], 50.0)
        value_f, grad_f = objective_and_gradient(
            _frozen(starts[0]), *(_frozen(a) for a in args[:3]), _frozen(A[0]), offsets[0], 50.0
        )
        assert value == value_f
        np.testing.assert_array_equal(grad, grad_f)


def test_env_segment_drop_in_equals_scenarios_env_segment():
    rng = np.random.default_rng(6)
    scen, ego0, env0 = jittered_starts(rng, 500)
    ego = rollout(ego0, random_controls(rng, 500))
    np.testing.assert_allclose(
        compiled_env_segment(env0, ego, scen.family, scen.params),
        env_segment(env0, ego, scen.family, scen.params),
        rtol=0,
        atol=1e-10,
    )


def test_simulate_plan_equals_simulate_segments():
    rng = np.random.default_rng(8)
    scen, ego0, env0 = jittered_starts(rng, 20)
    for i in range(20):
        plan = segment_plans(env0[i : i + 1], ego0[i : i + 1], scen.family[i : i + 1],
                               scen.params[i : i + 1])[0]  # fmt: skip
        controls = random_controls(rng, 6)
        got = simulate_plan(ego0[i], env0[i], plan, controls)
        ref = simulate_segments(
            np.tile(ego0[i], (6, 1)), controls, np.tile(env0[i], (6, 1)),
            np.full(6, scen.family[i]), np.tile(scen.params[i], (6, 1)),
        )  # fmt: skip
        np.testing.assert_array_equal(got[0], ref[0])
        np.testing.assert_array_equal(got[1], ref[1])


def test_compiled_contacts_equal_the_numpy_footprint_checks():
    """``compiled.contacts.contacts`` (the clips' collision flags and minimum gap) equals
    ``dynamics.in_collision`` and ``quality.gaps`` over states from overlapping to far
    apart, at every heading."""
    from app.driving.quality import gaps

    rng = np.random.default_rng(12)
    n = 4000
    ego = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(0, 2, n),
                           rng.uniform(-np.pi, np.pi, n), rng.uniform(0, 1, n)])  # fmt: skip
    offset = rng.normal(0, 0.12, (n, 2)) * rng.choice([0.3, 1.0, 3.0], (n, 1))
    env = ego.copy()
    env[:, :2] += offset
    env[:, 2] = rng.uniform(-np.pi, np.pi, n)
    hits, gap = contacts(ego, env)
    reference = in_collision(ego, env)
    assert 0.1 < reference.mean() < 0.9  # both kinds of states are there
    np.testing.assert_array_equal(hits, reference)
    np.testing.assert_allclose(gap, gaps(ego, env), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="shape"):
        contacts(ego, env[:-1])
