"""The JSON clip of a driving segment (app.driving.clips): layout, rounding, collisions, extras,
and the clips a query database hands to the browser."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.driving.clips import (
    CLIP_FORMAT,
    DECIMALS,
    FEATURE_DECIMALS,
    road_geometry,
    segment_clip,
)
from app.driving.dynamics import (
    CAR_LENGTH,
    CAR_WIDTH,
    DT,
    LANE_CENTRES,
    LANE_WIDTH,
    ROAD_EDGES,
    STATE_NAMES,
    STEPS,
    in_collision,
)
from app.driving.features import FEATURE_NAMES, raw_features
from app.driving.quality import gaps
from app.driving.sampling import MANOEUVRES
from app.driving.tree import level, node_label


def straight(x: float, y0: float = 0.0, v: float = 0.5, steps: int = STEPS) -> np.ndarray:
    """A car driving straight up the road at lateral position x: (steps + 1, 4) states."""
    t = np.arange(steps + 1) * DT
    return np.stack(
        [np.full_like(t, x), y0 + v * t, np.full_like(t, np.pi / 2), np.full_like(t, v)], 1
    )


def test_road_geometry_is_the_three_lane_road():
    road = road_geometry()
    assert road == {
        "lane_width": LANE_WIDTH,
        "lane_centres": list(LANE_CENTRES),
        "edges": list(ROAD_EDGES),
        "direction": "+y",
    }
    assert road["lane_centres"] == pytest.approx([-0.17, 0.0, 0.17])
    assert road["edges"] == pytest.approx([-0.34, 0.34])


def test_clip_layout_and_values():
    ego, env = straight(0.0), straight(LANE_WIDTH, y0=0.3, v=0.4)
    raw = raw_features(ego, env)
    scaled = (raw - 0.1) / 2.0
    clip = segment_clip(ego, env, raw, scaled, scenario="slow_leader", t0=5.0)
    assert clip["format"] == CLIP_FORMAT == "rdyn-clip/1"
    assert clip["dt"] == DT and clip["steps"] == STEPS and clip["t0"] == 5.0
    assert clip["state_names"] == list(STATE_NAMES)
    assert len(clip["ego"]) == len(clip["env"]) == STEPS + 1
    assert all(len(row) == 4 for row in clip["ego"] + clip["env"])
    assert clip["ego"][0] == pytest.approx([0.0, 0.0, round(np.pi / 2, 4), 0.5])
    assert clip["env"][-1][1] == pytest.approx(0.3 + 0.4 * STEPS * DT)
    assert clip["car"] == {"length": CAR_LENGTH, "width": CAR_WIDTH}
    assert clip["features"]["names"] == list(FEATURE_NAMES)
    assert clip["features"]["raw"] == pytest.approx(raw.tolist(), abs=10**-FEATURE_DECIMALS)
    assert clip["features"]["scaled"] == pytest.approx(scaled.tolist(), abs=10**-FEATURE_DECIMALS)
    assert clip["scenario"] == "slow_leader"
    assert clip["collision"] == {"any": False, "steps": []}
    # Side by side in neighbouring lanes: the footprint gap is a lane less a car width (at best).
    assert clip["min_gap"] == pytest.approx(round(float(gaps(ego, env).min()), DECIMALS))
    assert clip["min_gap"] >= LANE_WIDTH - CAR_WIDTH - 1e-4


def test_clip_is_plain_json_and_round_trips():
    ego, env = straight(-LANE_WIDTH), straight(0.0, y0=-0.4)
    clip = segment_clip(ego, env, np.arange(5.0), np.arange(5.0), extra={"query": 3})
    text = json.dumps(clip)
    assert json.loads(text) == clip


def test_states_are_rounded_and_negative_zero_is_normalised():
    ego = straight(0.0)
    ego[:, 0] = -1e-7  # rounds to -0.0
    ego[:, 3] = 0.123456789
    env = straight(LANE_WIDTH, y0=1.0)
    clip = segment_clip(ego, env, np.full(5, -1e-9), np.full(5, 1.23456789))
    xs = [row[0] for row in clip["ego"]]
    assert all(x == 0.0 and math.copysign(1.0, x) == 1.0 for x in xs)
    assert clip["ego"][0][3] == 0.1235
    assert all(math.copysign(1.0, v) == 1.0 for v in clip["features"]["raw"])
    assert clip["features"]["scaled"] == [1.234568] * 5
    assert all(isinstance(v, float) for v in clip["ego"][0])


def test_t0_is_rounded_to_microseconds():
    ego, env = straight(0.0), straight(LANE_WIDTH, y0=1.0)
    assert segment_clip(ego, env, np.zeros(5), np.zeros(5), t0=1 / 3)["t0"] == 0.333333


def test_extra_keys_are_merged_last():
    ego, env = straight(0.0), straight(LANE_WIDTH, y0=1.0)
    clip = segment_clip(
        ego, env, np.zeros(5), np.zeros(5), extra={"label": "q1A", "scenario": "override"}
    )
    assert clip["label"] == "q1A" and clip["scenario"] == "override"
    assert "label" not in segment_clip(ego, env, np.zeros(5), np.zeros(5))


@pytest.mark.parametrize(
    "ego_shape, env_shape",
    [((51, 4), (50, 4)), ((51, 3), (51, 3)), ((51, 4), (51, 5))],
)
def test_mismatched_or_malformed_states_are_refused(ego_shape, env_shape):
    with pytest.raises(ValueError, match=r"must both have shape \(T, 4\)"):
        segment_clip(np.zeros(ego_shape), np.zeros(env_shape), np.zeros(5), np.zeros(5))


def test_collision_steps_are_exactly_the_overlapping_states():
    ego = straight(0.0, v=0.8)
    env = straight(0.02, y0=1.5, v=0.2)  # the ego catches up with a slow car in its lane
    clip = segment_clip(ego, env, np.zeros(5), np.zeros(5))
    hits = [int(i) for i in np.flatnonzero(in_collision(ego, env))]
    assert hits and clip["collision"] == {"any": True, "steps": hits}
    # Overlap starts once the centre distance is below a car length and never ends after.
    dy = env[:, 1] - ego[:, 1]
    assert hits[0] == int(np.argmax(np.abs(dy) <= CAR_LENGTH))
    assert clip["min_gap"] == 0.0


def test_a_clip_of_other_features_keeps_their_names():
    ego, env = straight(0.0), straight(LANE_WIDTH, y0=1.0)
    clip = segment_clip(
        ego, env, np.array([1.0, 2.0]), np.array([0.0, 0.5]), feature_names=("a", "b")
    )
    assert clip["features"] == {"names": ["a", "b"], "raw": [1.0, 2.0], "scaled": [0.0, 0.5]}


def test_database_clips_carry_the_stored_features_and_node_times(small_db):
    q = 5
    clips = small_db.query_clips(q)
    assert len(clips) == small_db.n_nodes
    tree = small_db.tree_states(q)
    for node, clip in enumerate(clips):
        assert clip["query"] == q and clip["node"] == node
        assert clip["label"] == node_label(node)
        assert clip["manoeuvre"] == MANOEUVRES[int(small_db.manoeuvre[q, node])]
        assert clip["t0"] == level(node) * STEPS * DT
        assert clip["scenario"] == str(small_db.scenario_families[q])
        np.testing.assert_allclose(
            clip["features"]["raw"], small_db.raw_features[q, node], atol=1e-6
        )
        np.testing.assert_allclose(
            clip["features"]["scaled"], small_db.features[q, node], atol=1e-6
        )
        np.testing.assert_allclose(clip["ego"], tree.ego_states[0, node], atol=0.5e-4 + 1e-12)
        np.testing.assert_allclose(clip["env"], tree.env_states[0, node], atol=0.5e-4 + 1e-12)
    # One clip at a time gives the same as all clips of the query.
    assert small_db.clip(q, 4) == clips[4]
