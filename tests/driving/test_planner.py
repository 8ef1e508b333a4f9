"""Planner (validation trajectories) and validation weights."""

from __future__ import annotations

import numpy as np
import pytest

from app.driving.dynamics import INTERVALS, STEPS
from app.driving.features import FEATURE_NAMES
from app.driving.planner import EnvCar, plan_continuations, plan_for_query, query_start
from app.driving.rating import validation_weights
from app.driving.reference import continuation_rewards, feasibility, simulate_continuations

# Reward: stay near v = 1 (negative weight on (v − 1)²) and away from the road edges.
W_FAST_ON_ROAD = np.array([-1.0, -1.0, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def planned(small_db):
    q = int(np.flatnonzero(small_db.scenario_families == "slow_leader")[0])
    return q, plan_for_query(small_db, q, W_FAST_ON_ROAD, np.random.default_rng(3))


def test_optimum_beats_200_random_continuations(small_db, planned):
    q, seg = planned
    ego_state, env = query_start(small_db, q)
    random_controls = np.random.default_rng(4).uniform(-1, 1, size=(200, INTERVALS, 2))
    rewards = continuation_rewards(
        W_FAST_ON_ROAD, random_controls, ego_state, env, small_db.feature_mean, small_db.feature_std
    )
    assert seg.reward > rewards.max()


def test_planned_segment_is_consistent(small_db, planned):
    q, seg = planned
    ego_state, env = query_start(small_db, q)
    assert seg.controls.shape == (INTERVALS, 2) and np.all(np.abs(seg.controls) <= 1)
    assert seg.states.shape == seg.env_states.shape == (STEPS + 1, 4)
    np.testing.assert_array_equal(seg.states[0], ego_state)
    np.testing.assert_array_equal(seg.env_states[0], env.state)
    np.testing.assert_allclose(
        seg.features, (seg.raw_features - small_db.feature_mean) / small_db.feature_std
    )
    assert np.isclose(seg.reward, W_FAST_ON_ROAD @ seg.features)
    again = continuation_rewards(
        W_FAST_ON_ROAD, seg.controls[None], ego_state, env, small_db.feature_mean,
        small_db.feature_std,
    )  # fmt: skip
    assert np.isclose(again[0], seg.reward)
    assert seg.scenario == "slow_leader"
    clip = seg.clip()
    assert clip["t0"] == 5.0 and len(clip["ego"]) == STEPS + 1
    # This reward wants full throttle: the optimiser finds the accel bound.
    assert np.all(seg.controls[:, 1] > 0.95)


def test_planner_is_reproducible_for_a_seed(small_db, planned):
    q, seg = planned
    again = plan_for_query(small_db, q, W_FAST_ON_ROAD, np.random.default_rng(3))
    np.testing.assert_array_equal(again.controls, seg.controls)
    assert again.reward == seg.reward


def test_planner_with_a_fixed_environment_trajectory():
    ego_state = np.array([0.0, 0.0, np.pi / 2, 0.5])
    env_states = np.tile([0.17, 0.5, np.pi / 2, 0.0], (STEPS + 1, 1))  # parked car, next lane
    mean, std = np.zeros(5), np.ones(5)
    seg = plan_continuations(
        [W_FAST_ON_ROAD], ego_state, env_states, feature_mean=mean, feature_std=std,
        rng=np.random.default_rng(0), restarts=2,
    )[0]  # fmt: skip
    np.testing.assert_array_equal(seg.env_states, env_states)
    rnd = np.random.default_rng(1).uniform(-1, 1, size=(200, INTERVALS, 2))
    assert (
        seg.reward
        > continuation_rewards(W_FAST_ON_ROAD, rnd, ego_state, env_states, mean, std).max()
    )
    assert seg.scenario is None


def test_reactive_env_car_follows_the_planned_ego(small_db):
    q = int(np.flatnonzero(small_db.scenario_families == "tailgater")[0])
    ego_state, env = query_start(small_db, q)
    assert isinstance(env, EnvCar)
    slow, fast = np.tile([0.0, 0.2], (INTERVALS, 1)), np.tile([0.0, 1.0], (INTERVALS, 1))
    _, env_states = simulate_continuations(np.stack([slow, fast]), ego_state, env)
    assert env_states[0, -1, 1] < env_states[1, -1, 1]  # the tailgater keeps up with a fast ego


def test_validation_weights_hold_road_and_collision_components():
    w1 = np.array([0.3, -0.5, 0.2, -0.7, 0.1])
    w2 = np.array([-0.2, 0.4, -0.6, -0.1, 0.5])
    rng = np.random.default_rng(0)
    draws = [validation_weights(w1, w2, rng) for _ in range(3000)]
    assert set(draws[0]) == {"w1", "w2", "w1_perturbed", "w2_perturbed", "random"}
    held = [FEATURE_NAMES.index("road_boundary"), FEATURE_NAMES.index("proximity")]
    free = [i for i in range(5) if i not in held]
    for key, hat in (("w1_perturbed", w1), ("w2_perturbed", w2)):
        sample = np.array([d[key] for d in draws])
        np.testing.assert_array_equal(sample[:, held], np.broadcast_to(hat[held], (3000, 2)))
        # N(ŵ, (0.5|ŵ|)²): standard errors of mean and std are about 1.8% and 1.3% of 0.5|ŵ|.
        np.testing.assert_allclose(sample[:, free].mean(0), hat[free], atol=0.1 * 0.5 * 0.7)
        np.testing.assert_allclose(sample[:, free].std(0), 0.5 * np.abs(hat[free]), rtol=0.06)
    np.testing.assert_array_equal(draws[0]["w1"], w1)


def test_random_weights_are_wide_and_centred_on_one_of_the_two():
    w1 = np.array([1.0, -1.0, 0.0, 0.5, 0.5])  # zero at index 2: identifies centre ŵ_1
    w2 = np.array([-0.5, 0.0, 1.0, 0.5, -1.0])  # zero at index 1: identifies centre ŵ_2
    rng = np.random.default_rng(1)
    randoms = np.array([validation_weights(w1, w2, rng)["random"] for _ in range(400)])
    centre1, centre2 = randoms[:, 2] == 0.0, randoms[:, 1] == 0.0
    assert np.all(centre1 ^ centre2)  # exactly one centre per draw
    assert 0.4 < centre1.mean() < 0.6
    fixed = np.array(
        [validation_weights(w1, w2, rng, random_centre=0)["random"] for _ in range(3000)]
    )
    np.testing.assert_allclose(fixed.std(0)[[0, 1, 3, 4]], 2 * np.abs(w1[[0, 1, 3, 4]]), rtol=0.06)


def test_lockstep_runs_equal_runs_one_at_a_time(small_db):
    """The batched lockstep L-BFGS-B gives every run exactly what it gives alone."""
    from app.driving.compiled.world import RATING_ACCEL
    from app.driving.planner import OFFROAD_PENALTY
    from app.driving.reference import _minimise_all

    rng = np.random.default_rng(8)
    ego_state, env = query_start(small_db, 3)
    W = rng.normal(size=(6, 5))
    starts = rng.uniform(-1, 1, size=(6, 10))
    mean, std = small_db.feature_mean, small_db.feature_std
    args = (ego_state, env, mean, std, OFFROAD_PENALTY, RATING_ACCEL)
    together = _minimise_all(starts, W, args, maxiter=100)
    for i, res in enumerate(together):
        alone = _minimise_all(starts[i : i + 1], W[i : i + 1], args, maxiter=100)[0]
        np.testing.assert_array_equal(res.x, alone.x)
        assert (res.fun, res.nfev) == (alone.fun, alone.nfev)
    assert len({res.nfev for res in together}) > 1  # runs of different lengths were mixed


def test_validation_plans_each_weight_vector_like_planning_it_alone(small_db):
    from app.driving.planner import plan_validation

    rng = np.random.default_rng(2)
    weights = validation_weights(rng.normal(size=5), rng.normal(size=5), rng)
    plans = plan_validation(small_db, 4, weights, np.random.default_rng(5), restarts=2)
    starts = np.random.default_rng(5).uniform(-1.0, 1.0, size=(len(weights), 2, 10))
    for j, (name, w) in enumerate(weights.items()):
        alone = [plan_for_query(small_db, 4, w, _Fixed(starts[j, r]), restarts=1) for r in range(2)]
        best = max(alone, key=lambda seg: seg.reward)
        np.testing.assert_array_equal(plans[name].controls, best.controls)
        assert plans[name].reward == best.reward


class _Fixed:
    """An rng whose uniform draw is one given start (what plan_continuations draws first)."""

    def __init__(self, start: np.ndarray) -> None:
        self.start = start

    def uniform(self, low: float, high: float, size: tuple) -> np.ndarray:
        return self.start.reshape(size)


# --- The compiled exact-gradient planner against the finite-difference reference, and the
# bounds of rating clips (issue 10 item 5) -----------------------------------------------


def _ball(rng: np.random.Generator) -> np.ndarray:
    """A posterior-mean-like ŵ: uniform in the unit ball of R^5 (the study's prior)."""
    v = rng.normal(size=5)
    return v / np.linalg.norm(v) * rng.uniform() ** 0.2


def _rating_items(db, n_items: int, seed: int):
    """(query, weights) of rating items drawn like app/study/learning.py: validation_weights of
    two ŵ draws, demos whose q0 ends on the road, clear of E, heading within 30°."""
    from app.driving.dynamics import LANE_WIDTH, ROAD_EDGES, in_collision

    rng = np.random.default_rng(seed)
    demos = []
    for q in range(len(db)):
        ego, env = query_start(db, q)
        if (abs(ego[0]) < ROAD_EDGES[1] - LANE_WIDTH / 2 and not in_collision(ego, env.state)
                and abs(ego[2] - np.pi / 2) < np.radians(30)):  # fmt: skip
            demos.append(q)
    assert len(demos) >= n_items // 2
    return [(demos[i % len(demos)], validation_weights(_ball(rng), _ball(rng), rng), rng)
            for i in range(n_items)]  # fmt: skip


def _objective(seg, w, rho):
    return seg.reward - rho * float(feasibility(seg.states, seg.env_states))


@pytest.fixture(scope="module")
def quality_db():
    from app.driving.querydb import build_query_database

    return build_query_database(30, 2, 5)


@pytest.mark.slow
def test_exact_planner_is_as_good_as_the_finite_difference_reference(quality_db):
    """Over 50 weight vectors (10 rating items, restarts=2, the rating-clip penalty and
    acceleration bounds, the same starts), the exact-gradient planner's objective is, summed,
    at least the finite-difference L-BFGS-B result's less 1%; per vector it is within 1% of
    it or better for ≥ 80%, and better by more than 1% at least as often as worse by more
    (2026-12-25, with the asphalt bar of issue 27: 86% within or better, 28% better, 14%
    worse; local optima of a kinked objective from two starts, summed +3.5%)."""
    from app.driving.planner import OFFROAD_PENALTY, plan_validation
    from app.driving.reference import plan_validation as reference_plan

    new, ref = [], []
    for q, weights, rng in _rating_items(quality_db, 10, seed=21):
        seed = int(rng.integers(1 << 30))
        kw = dict(restarts=2, offroad=OFFROAD_PENALTY)
        fd = reference_plan(quality_db, q, weights, np.random.default_rng(seed), method="fd", **kw)
        ex = plan_validation(quality_db, q, weights, np.random.default_rng(seed), **kw)
        for name, w in weights.items():
            ref.append(_objective(fd[name], w, OFFROAD_PENALTY))
            new.append(_objective(ex[name], w, OFFROAD_PENALTY))
    new, ref = np.array(new), np.array(ref)
    assert len(new) >= 50
    assert new.sum() >= ref.sum() - 0.01 * np.abs(ref).sum()
    assert np.mean(new >= ref - 0.01 * np.abs(ref)) >= 0.8
    assert np.mean(new > ref + 0.01 * np.abs(ref)) >= np.mean(new < ref - 0.01 * np.abs(ref))


def test_forward_mode_planner_and_unknown_methods(small_db):
    """method="forward" (the previous exact planner, kept for the bench) plans the same item;
    both plans' objectives (reward − ρ·feasibility) beat 100 random continuations'; an
    unknown method is refused."""
    from app.driving.planner import OFFROAD_PENALTY, plan_validation
    from app.driving.reference import plan_validation as reference_plan

    rng = np.random.default_rng(9)
    weights = validation_weights(rng.normal(size=5), rng.normal(size=5), rng)
    kw = dict(restarts=2, offroad=OFFROAD_PENALTY)
    fwd = reference_plan(small_db, 6, weights, np.random.default_rng(1), method="forward", **kw)
    adj = plan_validation(small_db, 6, weights, np.random.default_rng(1), **kw)
    ego_state, env = query_start(small_db, 6)
    rnd = np.random.default_rng(2).uniform(-1, 1, size=(100, INTERVALS, 2))
    rnd[..., 1] = (rnd[..., 1] + 1) / 2  # within the rating clips' accelerations, [0, 1]
    penalty = OFFROAD_PENALTY * feasibility(*simulate_continuations(rnd, ego_state, env))
    for name, w in weights.items():
        best = (continuation_rewards(w, rnd, ego_state, env, small_db.feature_mean,
                                     small_db.feature_std) - penalty).max()  # fmt: skip
        for plans in (fwd, adj):
            assert plans[name].states.shape == (STEPS + 1, 4)
            assert _objective(plans[name], w, OFFROAD_PENALTY) > best - 0.01 * abs(best)
    with pytest.raises(ValueError, match="method"):
        reference_plan(small_db, 6, weights, np.random.default_rng(1), method="reverse")


def test_unit_scale_keeps_means_in_the_unit_ball_and_brings_wider_ones_back():
    """Rating clips' penalty is tuned for ‖w‖ ≤ 1: ŵ from a wider prior bound is scaled by
    its largest norm (directions kept); means already inside are returned unchanged."""
    from app.driving.rating import unit_scale

    inside = np.array([[0.3, -0.4, 0.1, 0.0, 0.2], [0.0, 0.9, 0.0, 0.1, -0.2]])
    assert unit_scale(inside) is inside
    wide = np.array([[1.5, -2.0, 0.5, 0.0, 1.0], [0.0, 0.6, 0.0, 0.2, -0.4]])
    scaled = unit_scale(wide)
    norms = np.linalg.norm(scaled, axis=1)
    assert norms.max() == pytest.approx(1.0)
    np.testing.assert_allclose(scaled * np.linalg.norm(wide[0]), wide)


def test_only_tests_and_the_bench_use_the_reference_planners():
    """``app.driving.reference`` is a labelled reference: no module of ``app/`` imports it
    (lazy imports included), and the production planner has no method selection."""
    import inspect

    import app.driving.planner as planner
    from tests.test_layering import ROOT, imported_modules

    users = [path.relative_to(ROOT).as_posix() for path in sorted((ROOT / "app").rglob("*.py"))
             if "app.driving.reference" in imported_modules(path)]  # fmt: skip
    assert users == []
    for plan in (planner.plan_continuations, planner.plan_validation, planner.plan_for_query):
        assert "method" not in inspect.signature(plan).parameters
