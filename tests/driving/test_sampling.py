"""The manoeuvre library: each manoeuvre does what its label says, smoothly and on the road."""

from __future__ import annotations

import numpy as np
import pytest

from app.driving.dynamics import LANE_WIDTH, rollout
from app.driving.quality import segment_quality
from app.driving.sampling import (
    MANOEUVRES,
    choose_manoeuvres,
    feasible,
    make_plan,
    plan_controls,
    sample_segments,
)
from app.driving.scenarios import FAMILIES, env_segment

M = 40
SLOW = FAMILIES.index("slow_leader")


def _run(name: str, ego_x: float = 0.0, env=(-0.17, -3.0, np.pi / 2, 0.3), v0: float = 0.6):
    """Carry out one manoeuvre M times from the same start; return ego, env states, controls."""
    rng = np.random.default_rng(1)
    ego0 = np.tile([ego_x, 0.0, np.pi / 2, v0], (M, 1))
    env0 = np.tile(env, (M, 1))
    family = np.full(M, SLOW)
    params = np.tile([1.0, 0.0, env[3], env[3]], (M, 1))
    plan = make_plan(np.full(M, MANOEUVRES.index(name)), ego0, env0, rng)
    controls = plan_controls(plan, ego0, env0, family, params)
    ego = rollout(ego0, controls)
    return ego, env_segment(env0, ego, family, params), controls


def test_controls_are_bounded_float32_values():
    ego, _, controls = _run("change_lane_left")
    assert controls.shape == (M, 5, 2) and np.abs(controls).max() <= 1.0
    np.testing.assert_array_equal(controls, controls.astype(np.float32).astype(np.float64))


@pytest.mark.parametrize(
    ("name", "target"), [("keep_lane", 0.0), ("change_lane_left", -LANE_WIDTH),
                         ("change_lane_right", LANE_WIDTH), ("hesitate", 0.0)],
)  # fmt: skip
def test_lateral_manoeuvres_end_where_they_should(name, target):
    ego, env, _ = _run(name)
    assert np.abs(ego[:, -1, 0] - target).max() < 0.03
    q = segment_quality(ego, env)
    assert q["on_asphalt"].all() and (q["max_heading"] < np.radians(21)).all()
    if name == "hesitate":  # goes part of the way towards a neighbouring lane first
        assert (np.abs(ego[:, :, 0]).max(axis=1) > 0.05).all()


def test_speed_manoeuvres_change_speed():
    up, _, _ = _run("speed_up", v0=0.4)
    down, _, _ = _run("brake", v0=0.8)
    assert (up[:, -1, 3] > 0.55).all() and (down[:, -1, 3] < 0.6).all()
    assert (down[..., 3] >= 0).all()  # braking never reverses


def test_follow_keeps_a_gap_behind_a_slow_leader():
    ego, env, _ = _run("follow", env=(0.0, 0.6, np.pi / 2, 0.3), v0=0.7)
    q = segment_quality(ego, env)
    assert not q["collision"].any() and (q["min_gap"] > 0.01).all()
    assert np.abs(ego[:, -1, 3] - 0.3).max() < 0.2


def test_drift_goes_onto_the_shoulder_and_comes_back():
    ego, env, _ = _run("drift_shoulder", ego_x=LANE_WIDTH)
    q = segment_quality(ego, env)
    assert not q["on_asphalt"].any() and q["on_road"].all() and q["ends_on_asphalt"].all()


def test_lane_change_waits_for_the_car_alongside():
    # E level with the ego in the left lane: the change to the left waits.
    ego, env, _ = _run("change_lane_left", env=(-0.17, 0.0, np.pi / 2, 0.6), v0=0.6)
    q = segment_quality(ego, env)
    assert not q["collision"].any()
    assert (ego[:, 10, 0] > -0.03).all()  # still in its lane after 1 s


def test_feasibility_and_choice():
    ego0 = np.array([[-0.17, 0, np.pi / 2, 0.5], [0.17, 0, np.pi / 2, 0.5], [0, 0, np.pi / 2, 0.5]])
    env0 = np.array(
        [[-0.17, 0.6, np.pi / 2, 0.3], [0.0, 0.1, np.pi / 2, 0.5], [0.17, -2, np.pi / 2, 1]]
    )
    ok = feasible(ego0, env0)
    col = {n: i for i, n in enumerate(MANOEUVRES)}
    assert (
        not ok[0, col["change_lane_left"]] and ok[0, col["follow"]] and ok[0, col["drift_shoulder"]]
    )
    assert (
        ok[1, col["merge_behind"]]
        and not ok[1, col["follow"]]
        and not ok[1, col["change_lane_right"]]
    )
    assert not ok[2, col["drift_shoulder"]] and not ok[2, col["merge_in_front"]]
    rng = np.random.default_rng(0)
    picks = choose_manoeuvres(np.repeat(ego0, 300, 0), np.repeat(env0, 300, 0), rng, 0.01)
    assert ok[np.repeat(np.arange(3), 300), picks].all()
    avoid = np.full(900, col["keep_lane"])
    picks = choose_manoeuvres(np.repeat(ego0, 300, 0), np.repeat(env0, 300, 0), rng, 0.0, avoid)
    assert not (picks == col["keep_lane"]).any()


def test_sample_segments_is_deterministic():
    ego0 = np.tile([0.0, 0.0, np.pi / 2, 0.5], (20, 1))
    env0 = np.tile([0.17, 0.4, np.pi / 2, 0.4], (20, 1))
    fam, par = np.full(20, SLOW), np.tile([1.0, 0, 0.4, 0.4], (20, 1))
    a = sample_segments(ego0, env0, fam, par, np.random.default_rng(3))
    b = sample_segments(ego0, env0, fam, par, np.random.default_rng(3))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
