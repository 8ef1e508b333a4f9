"""The navigation query database: shapes, heap order, continuity, storage, determinism."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.driving.tree import node_label
from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.querydb import (
    NavigationDatabase,
    NavigationDatabaseError,
    build_navigation_database,
)
from app.navigation.simulate import FEATURE_NAMES, SIDE_RANGE, raw_features
from app.worlds.base import QueryDb
from app.worlds.registry import load_query_database


def test_shapes_and_heap_order(nav_db):
    assert isinstance(nav_db, QueryDb)
    assert nav_db.world == "navigation" and len(nav_db) == 20 and nav_db.n_nodes == 7
    assert nav_db.features.shape == nav_db.raw_features.shape == (20, 7, len(FEATURE_NAMES))
    assert nav_db.feature_names == FEATURE_NAMES
    flat = nav_db.features.reshape(-1, len(FEATURE_NAMES))
    np.testing.assert_allclose(flat.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(flat.std(axis=0), 1.0, atol=1e-9)
    clips = nav_db.query_clips(3)
    assert [c["label"] for c in clips] == [node_label(n) for n in range(7)]
    assert [c["node"] for c in clips] == list(range(7)) and {c["query"] for c in clips} == {3}
    assert [c["t0"] for c in clips] == [0.0, 3.0, 3.0, 6.0, 6.0, 6.0, 6.0]
    assert clips[5] == nav_db.clip(3, 5)
    with pytest.raises(IndexError):
        nav_db.clip(20, 0)
    with pytest.raises(IndexError):
        nav_db.clip(0, 7)


def test_every_agent_continues_from_its_parent(nav_db):
    tree = nav_db.trees_states(slice(None))
    for child in range(1, 7):
        parent = (child - 1) // 2
        np.testing.assert_array_equal(tree.robot[:, child, 0], tree.robot[:, parent, -1])
        np.testing.assert_array_equal(tree.peds[:, child, :, 0], tree.peds[:, parent, :, -1])
    # the options differ: the robot does different things and the people react to it
    assert np.abs(tree.robot[:, 1, -1] - tree.robot[:, 2, -1]).max() > 0.1
    np.testing.assert_array_equal(raw_features(tree.robot, tree.peds, tree.controls),
                                  nav_db.raw_features)  # fmt: skip


def test_robot_stays_within_its_bounds(nav_db):
    tree = nav_db.trees_states(slice(None))
    assert tree.robot[..., 3].min() >= 0 and tree.robot[..., 3].max() <= rb.MAX_SPEED
    assert np.abs(tree.controls[..., 1]).max() <= rb.MAX_TURN
    assert tree.controls[..., 0].min() >= -rb.MAX_DECEL
    assert tree.controls[..., 0].max() <= rb.MAX_ACCEL


def _straight(left: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The robot at 1 m/s along +x, a person walking beside it ``left`` m to its left and one
    far away; no controls."""
    t = np.arange(rb.STEPS + 1) * rb.DT
    robot = np.stack([1 + t, np.full_like(t, 2.0), 0 * t, np.ones_like(t)], axis=-1)
    near = np.stack([1 + t, 2.0 + left + 0 * t, 0 * t, np.ones_like(t), 0 * t], axis=-1)
    far = near + np.array([100.0, 0, 0, 0, 0])
    return robot, np.stack([near, far]), np.zeros((rb.STEPS, 2))


def test_features_of_a_hand_made_segment():
    robot, peds, ctrl = _straight(1.0)
    progress, proximity, keep_right, stopped, effort = raw_features(robot, peds, ctrl)
    assert progress == pytest.approx(3.0 / (rb.MAX_SPEED * 3.0))
    gap = 1.0 - rb.RADIUS - pd.RADIUS
    assert proximity == pytest.approx(math.exp(-gap / 0.5))
    assert keep_right == pytest.approx(math.exp(-1 / (2 * SIDE_RANGE**2)) * math.tanh(2.0))
    assert stopped == pytest.approx(math.exp(-25.0)) and effort == 0.0
    assert raw_features(*_straight(-1.0))[2] == pytest.approx(-keep_right)  # passed on its left
    robot[:, 3], robot[:, 0] = 0.0, 1.0  # standing still
    ctrl[:, 0] = rb.MAX_ACCEL
    f = raw_features(robot, peds, ctrl)
    assert f[0] == 0.0 and f[3] == 1.0 and f[4] == pytest.approx(0.5)


def test_save_load_round_trip(nav_db, nav_file):
    back = NavigationDatabase.load(nav_file)
    assert back.checksum == nav_db.checksum
    np.testing.assert_array_equal(back.features, nav_db.features)
    assert back.clip(4, 6) == nav_db.clip(4, 6)
    via_registry = load_query_database(nav_file)
    assert type(via_registry) is NavigationDatabase and via_registry.checksum == nav_db.checksum
    with np.load(nav_file) as npz:
        meta = json.loads(str(npz["metadata"]))
    assert meta["format"] == "rdyn-querydb" and meta["world"] == "navigation"
    assert meta["feature_names"] == list(FEATURE_NAMES) and meta["version"] == 1


def _rewrite(src, dst, **changes) -> None:
    with np.load(src) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(changes)
    with open(dst, "wb") as fh:
        np.savez_compressed(fh, **arrays)


def test_tampered_or_foreign_files_are_refused(nav_file, tmp_path):
    with np.load(nav_file) as npz:
        raw = npz["raw_features"].copy()
        meta = json.loads(str(npz["metadata"]))
    raw[0, 0, 0] += 0.5
    _rewrite(nav_file, tmp_path / "tampered.npz", raw_features=raw)
    with pytest.raises(NavigationDatabaseError, match="tampered.npz: checksum mismatch"):
        NavigationDatabase.load(tmp_path / "tampered.npz")
    meta["world"] = "driving"
    _rewrite(nav_file, tmp_path / "other.npz", metadata=np.array(json.dumps(meta)))
    foreign = "other.npz: a database of the 'driving' world"
    with pytest.raises(NavigationDatabaseError, match=foreign):
        NavigationDatabase.load(tmp_path / "other.npz")
    (tmp_path / "cut.npz").write_bytes(nav_file.read_bytes()[:500])
    with pytest.raises(NavigationDatabaseError, match="cut.npz: unreadable"):
        NavigationDatabase.load(tmp_path / "cut.npz")


def test_deterministic_by_seed(nav_db):
    again = build_navigation_database(20, subqueries=2, seed=7)
    assert again.checksum == nav_db.checksum
    assert build_navigation_database(20, subqueries=2, seed=8).checksum != nav_db.checksum


def test_no_near_duplicate_options(nav_db):
    a, b = nav_db.features[:, 1::2], nav_db.features[:, 2::2]
    assert np.linalg.norm(a - b, axis=-1).min() >= nav_db.min_option_distance
