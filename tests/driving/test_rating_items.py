"""Rating items a person can judge (issue 27 item 1): every planned continuation passes the
query database's bar and never reverses, near-identical continuations are redrawn, and what
planning did is recorded."""

from __future__ import annotations

import numpy as np
import pytest

from app.driving.compiled.world import RATING_ACCEL, accel_map, parameters_of, physical_controls
from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    CAR_LENGTH,
    CAR_WIDTH,
    CONTROL_BOUNDS,
    INTERVALS,
    STEPS,
)
from app.driving.features import FEATURE_NAMES
from app.driving.planner import OFFROAD_PENALTY, plan_continuations, query_start
from app.driving.quality import MIN_CLEARANCE, RATING_CHECKS, rating_clip_checks, rating_clip_ok
from app.driving.rating import (
    DUPLICATE_DISTANCE,
    MAX_DEMOS,
    _drawn,
    path_distance,
    plan_rating_item,
    unit_scale,
)

SPEED, ROAD = FEATURE_NAMES.index("speed"), FEATURE_NAMES.index("road_boundary")


def _posterior_means(rng: np.random.Generator, k: int) -> np.ndarray:
    """Posterior-mean-like ŵ_j (k, 5) on the penalty's scale: directions uniform, norms from
    weakly identified (0.2) to confident (3, the prior bound 5 allows it), one in three with
    a positive speed or road-boundary weight (the two causes the issue names)."""
    w = rng.normal(size=(k, 5)) * rng.uniform(0.2, 3.0)
    if rng.random() < 1 / 3:
        w[:, rng.choice([SPEED, ROAD])] = np.abs(w[:, SPEED]) + 0.5
    return unit_scale(w)


def _states(x=0.0, theta=np.pi / 2, v=0.5, y=0.0):
    """One state (x, y, θ, v) repeated over a clip: (STEPS + 1, 4)."""
    return np.tile([x, y, theta, v], (STEPS + 1, 1)).astype(float)


def test_rating_clip_checks_known_answers():
    """Each check fails exactly where the drawing shows the fault: a footprint past the outer
    lane line (onto the shoulder), a heading beyond 25°, a gap to the other car below 0.01,
    a negative speed, the other car off the road."""
    far = _states(x=-0.17, y=5.0)
    ok = _states()
    cases = {
        "on_asphalt": (_states(x=ASPHALT_HALF_WIDTH - CAR_WIDTH / 2 + 0.002), far),
        "heading": (_states(theta=np.pi / 2 + np.radians(26)), far),
        "clearance": (ok, _states(x=CAR_WIDTH + MIN_CLEARANCE / 2)),
        "forward": (_states(v=-0.01), far),
        "env_on_road": (ok, _states(x=0.4, y=5.0)),
        "env_heading": (ok, _states(x=-0.17, y=5.0, theta=np.pi / 2 + np.radians(50))),
    }
    for name, (ego, env) in cases.items():
        checks = rating_clip_checks(ego, env)
        assert [c for c in RATING_CHECKS if not checks[c]] == [name], name
        assert not rating_clip_ok(ego, env)
    edge = _states(x=ASPHALT_HALF_WIDTH - CAR_WIDTH / 2 - 0.002, v=0.0)
    assert rating_clip_ok(edge, _states(x=0.0, y=CAR_LENGTH + MIN_CLEARANCE + 0.001))


def test_acceleration_bounds_map_the_optimisers_box():
    """The control box is the identity bit for bit; rating bounds map [−1, 1] onto [0, 1];
    parameters_of inverts physical_controls; bounds outside the box are refused."""
    assert accel_map(CONTROL_BOUNDS).tolist() == [0.0, 1.0]
    X = np.random.default_rng(0).uniform(-1.0, 1.0, size=(7, 2 * INTERVALS))
    np.testing.assert_array_equal(physical_controls(X, CONTROL_BOUNDS), X.reshape(7, INTERVALS, 2))
    controls = physical_controls(X, RATING_ACCEL)
    assert controls[..., 1].min() >= 0.0 and controls[..., 1].max() <= 1.0
    np.testing.assert_allclose(parameters_of(controls, RATING_ACCEL), X, atol=1e-15)
    for bad in [(-1.5, 1.0), (0.5, 0.5), (1.0, 0.0)]:
        with pytest.raises(ValueError, match="acceleration bounds"):
            accel_map(bad)


def test_a_positive_speed_weight_stops_instead_of_reversing(default_settings_db):
    """speed is (v − 1)², largest at v = −1: the paper's box drives such a w backwards; a
    rating clip (the penalty and its acceleration bounds) slows down and never reverses."""
    db = default_settings_db
    ego, env = query_start(db, 5)
    w = np.zeros(5)
    w[SPEED] = 1.0
    kw = dict(feature_mean=db.feature_mean, feature_std=db.feature_std, restarts=2)
    paper = plan_continuations([w], ego, env, rng=np.random.default_rng(1), **kw)[0]
    rating = plan_continuations(
        [w], ego, env, rng=np.random.default_rng(1), offroad=OFFROAD_PENALTY, **kw
    )[0]
    assert paper.states[:, 3].min() < -0.5  # the cause, as the issue measured it
    assert rating.states[:, 3].min() >= 0.0 and rating.states[-1, 3] < 0.1
    assert rating_clip_ok(rating.states, rating.env_states)


def test_a_positive_road_boundary_weight_stays_on_the_asphalt(default_settings_db):
    """road_boundary peaks on the road edges: a rating clip for a positive weight keeps the
    car's footprint inside the outer lane line (it used to ride the grey shoulder)."""
    db = default_settings_db
    w = np.zeros(5)
    w[ROAD] = 1.0
    for q in range(6):
        ego, env = query_start(db, q)
        seg = plan_continuations(
            [w], ego, env, feature_mean=db.feature_mean, feature_std=db.feature_std,
            rng=np.random.default_rng(q), restarts=2, offroad=OFFROAD_PENALTY,
        )[0]  # fmt: skip
        checks = rating_clip_checks(seg.states, seg.env_states)
        assert checks["on_asphalt"], q


def _audit(db, items: int, k: int, seed: int):
    rng = np.random.default_rng(seed)
    allowed = np.arange(len(db))
    return [plan_rating_item(db, list(_posterior_means(rng, k)), rng, allowed=allowed)
            for _ in range(items)]  # fmt: skip


@pytest.mark.slow
def test_every_rating_clip_passes_the_bar_over_170_weight_vectors(default_settings_db):
    """24 items of k = 2 (120 vectors: ŵ_j, perturbed, random) and 7 of k = 3 (49) for
    posterior means drawn to include positive speed and road weights: every continuation
    stays on the asphalt, within 25°, 0.01 clear of the other car and never reverses; no
    drawn vector (perturbed, random) plans a clip near-identical to another one's (only two
    learned modes that plan alike may remain, recorded), at least 90% of items have no
    near-identical pair at all (2026-12-25, the 0.03 database: 28 of 31), and every item's
    record says truly whether it passed and which demos were tried."""
    items = _audit(default_settings_db, 24, 2, seed=27) + _audit(default_settings_db, 7, 3, 28)
    vectors = sum(len(item.plans) for item in items)
    assert vectors >= 169
    clean = 0
    for item in items:
        segs = list(item.plans.values())
        ego = np.array([s.states for s in segs])
        env = np.array([s.env_states for s in segs])
        assert rating_clip_ok(ego, env).all(), item.record
        assert ego[..., 3].min() >= 0.0
        names = list(item.plans)
        pairs = {(a, b): path_distance(item.plans[a].states, item.plans[b].states)
                 for i, a in enumerate(names) for b in names[i + 1 :]}  # fmt: skip
        closest = min(pairs.values())
        for (a, b), d in pairs.items():
            assert d >= DUPLICATE_DISTANCE or not (_drawn(a) or _drawn(b)), (a, b, d)
        assert item.record["passed"] == (closest >= DUPLICATE_DISTANCE)
        assert item.record["min_distance"] == pytest.approx(closest, abs=1e-4)
        assert 1 <= len(item.record["attempts"]) <= MAX_DEMOS
        assert item.record["attempts"][-1]["db_query"] == item.db_query or not item.record["passed"]
        clean += item.record["passed"]
    assert clean / len(items) >= 0.9


def test_two_identical_modes_are_recorded_not_hidden(default_settings_db):
    """ŵ_1 = ŵ_2 plan alike from every demo: the item still comes back (the best of
    ``MAX_DEMOS`` demos), recording the pair as near-identical and passed False; drawn
    vectors that copied a ŵ are redrawn; and the item replays bit for bit from its seed."""
    db = default_settings_db
    hat = unit_scale(np.array([[-0.5, -1.0, 1.0, -1.0, 0.0]]))[0]  # keep a lane, full speed

    def plan(seed):
        rng = np.random.default_rng(seed)
        return plan_rating_item(db, [hat, hat.copy()], rng, allowed=np.arange(len(db)))

    item = plan(3)
    assert not item.record["passed"]
    assert len(item.record["attempts"]) == MAX_DEMOS
    for attempt in item.record["attempts"]:
        assert ["w1", "w2"] in [pair[:2] for pair in attempt["duplicates"]]
    again = plan(3)
    assert again.record == item.record and again.db_query == item.db_query
    for name in item.plans:
        np.testing.assert_array_equal(again.plans[name].states, item.plans[name].states)
        np.testing.assert_array_equal(again.weights[name], item.weights[name])


def test_equal_vectors_are_planned_once(default_settings_db):
    """Two names with one vector share one plan (with different starts one reward could land
    in two optima, and two identical learned modes would look different)."""
    from app.driving.planner import plan_validation

    w = unit_scale(np.array([[-0.5, -1.0, 1.0, -1.0, 0.0]]))[0]
    other = unit_scale(np.array([[0.2, -1.0, -1.0, -1.0, 0.5]]))[0]
    plans = plan_validation(default_settings_db, 7, {"a": w, "b": other, "c": w.copy()},
                            np.random.default_rng(0), restarts=2,
                            offroad=OFFROAD_PENALTY)  # fmt: skip
    assert plans["a"] is plans["c"] and plans["a"] is not plans["b"]


def test_of_two_look_alike_drawn_vectors_the_less_redrawn_is_drawn_again():
    from app.driving.rating import _Review

    review = _Review(failed={}, duplicates=[("w1_perturbed", "w2_perturbed", 0.01)])
    assert review.to_redraw({}) == ["w2_perturbed"]
    assert review.to_redraw({"w2_perturbed": 2, "w1_perturbed": 1}) == ["w1_perturbed"]
    assert _Review({}, [("w2_perturbed", "random", 0.0)]).to_redraw({}) == ["random"]
    assert _Review({}, [("w1", "w2", 0.0)]).to_redraw({}) == []  # learned modes stay
    assert _Review({}, [("w1", "w2_perturbed", 0.0)]).to_redraw({"w2_perturbed": 9}) == [
        "w2_perturbed"
    ]
