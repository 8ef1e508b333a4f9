"""Query database: determinism, near-duplicate filter, families, storage, clips."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from app.driving.dynamics import STEPS, in_collision
from app.driving.features import FEATURE_NAMES, feature_scaling
from app.driving.querydb import (
    MIN_OPTION_DISTANCE,
    QueryDatabase,
    QueryDatabaseError,
    build_query_database,
    near_duplicate_pairs,
    option_distance,
)
from app.driving.scenarios import FAMILIES


def test_shapes_scaling_and_metadata(small_db):
    n, nodes = len(small_db), small_db.n_nodes
    assert (n, nodes) == (40, 7)
    assert small_db.features.shape == small_db.raw_features.shape == (n, nodes, 5)
    assert small_db.features.dtype == np.float64
    assert small_db.controls.shape == (n, nodes, 5, 2) and small_db.controls.dtype == np.float32
    assert np.all(np.abs(small_db.controls) <= 1.0)
    assert small_db.feature_names == FEATURE_NAMES
    mean, std = feature_scaling(small_db.raw_features)
    np.testing.assert_allclose(small_db.feature_mean, mean)
    np.testing.assert_allclose(small_db.feature_std, std)
    np.testing.assert_allclose(small_db.features, (small_db.raw_features - mean) / std)
    assert len(small_db.checksum) == 64 and int(small_db.checksum, 16) >= 0


def test_builder_is_deterministic_for_a_seed(small_db):
    again = build_query_database(40, subqueries=2, seed=11)
    assert again.checksum == small_db.checksum
    np.testing.assert_array_equal(again.raw_features, small_db.raw_features)
    other = build_query_database(40, subqueries=2, seed=12)
    assert other.checksum != small_db.checksum


def test_no_near_duplicate_pair_in_a_built_database(small_db):
    bad = near_duplicate_pairs(small_db.raw_features, small_db.feature_std, MIN_OPTION_DISTANCE)
    assert bad.shape == (40, 3) and not bad.any()
    for p in range(3):
        a, b = small_db.raw_features[:, 2 * p + 1], small_db.raw_features[:, 2 * p + 2]
        assert option_distance(a, b, small_db.feature_std).min() >= MIN_OPTION_DISTANCE


def test_filter_is_not_vacuous():
    """Without the filter, random queries do contain pairs below the threshold."""
    unfiltered = build_query_database(40, subqueries=2, seed=11, min_option_distance=0.0)
    bad = near_duplicate_pairs(unfiltered.raw_features, unfiltered.feature_std, MIN_OPTION_DISTANCE)
    assert bad.any()


def test_filter_flags_a_constructed_near_duplicate(small_db):
    raw = small_db.raw_features[:3].copy()
    std = small_db.feature_std
    raw[1, 4] = raw[1, 3] + 0.01 * std  # node 1's options: distance √5·0.01
    raw[2, 2] = raw[2, 1] + np.array([0.6, 0, 0, 0, 0]) * std  # distance 0.6: kept
    bad = near_duplicate_pairs(raw, std, MIN_OPTION_DISTANCE)
    assert bad[1, 1] and not bad[2, 0]
    assert bad.sum() == 1
    assert np.isclose(option_distance(raw[1, 3], raw[1, 4], std), np.sqrt(5) * 0.01)


def test_every_family_represented_and_no_initial_collision(small_db):
    assert set(small_db.scenario_families) == set(FAMILIES)
    assert not in_collision(small_db.ego_initial, small_db.env_initial).any()


def test_save_load_round_trip(small_db, tmp_path):
    path = tmp_path / "q.npz"
    small_db.save(path)
    loaded = QueryDatabase.load(path)
    assert loaded.checksum == small_db.checksum
    assert (loaded.subqueries, loaded.seed, len(loaded)) == (2, 11, 40)
    for name in ("family", "controls", "raw_features", "features", "ego_initial", "env_initial"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(small_db, name))
    np.testing.assert_array_equal(loaded.scenario_families, small_db.scenario_families)
    assert loaded.clip(3, 5) == small_db.clip(3, 5)


def test_tampered_content_is_refused(small_db, tmp_path):
    path = tmp_path / "q.npz"
    small_db.save(path)
    with np.load(path) as npz:
        content = {k: npz[k] for k in npz.files}
    content["raw_features"] = content["raw_features"].copy()
    content["raw_features"][0, 0, 0] += 1e-9
    np.savez_compressed(tmp_path / "t.npz", **content)
    with pytest.raises(QueryDatabaseError, match="checksum mismatch"):
        QueryDatabase.load(tmp_path / "t.npz")


def test_corrupted_file_is_refused(small_db, tmp_path):
    path = tmp_path / "q.npz"
    small_db.save(path)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    with pytest.raises(QueryDatabaseError, match="corrupted|unreadable"):
        QueryDatabase.load(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip file")
    with pytest.raises(QueryDatabaseError, match="unreadable"):
        QueryDatabase.load(tmp_path / "junk.npz")


def test_a_foreign_npz_is_refused(tmp_path):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(QueryDatabaseError):
        QueryDatabase.load(tmp_path / "other.npz")
    assert zipfile.is_zipfile(tmp_path / "other.npz")


def test_clip_is_json_with_the_right_shapes_and_features(small_db):
    for q, node in [(0, 0), (5, 2), (39, 6)]:
        clip = small_db.clip(q, node)
        text = json.dumps(clip)
        assert json.loads(text) == clip
        assert clip["dt"] == 0.1 and clip["steps"] == STEPS
        assert len(clip["ego"]) == len(clip["env"]) == STEPS + 1
        assert all(len(row) == 4 for row in clip["ego"] + clip["env"])
        assert clip["features"]["names"] == list(FEATURE_NAMES)
        np.testing.assert_allclose(
            clip["features"]["scaled"], small_db.features[q, node], atol=1e-6
        )
        np.testing.assert_allclose(
            clip["features"]["raw"], small_db.raw_features[q, node], atol=1e-6
        )
        assert clip["scenario"] == small_db.scenario_families[q]
        assert clip["road"]["lane_centres"] == [-0.17, 0.0, 0.17]
        assert clip["car"] == {"length": 0.15, "width": 0.075}
        assert (clip["query"], clip["node"]) == (q, node)
        ego, env = small_db.segment_states(q, node)
        np.testing.assert_allclose(clip["ego"], ego, atol=5e-5)
        np.testing.assert_allclose(clip["env"], env, atol=5e-5)


def test_query_clips_chain_in_time(small_db):
    clips = small_db.query_clips(2)
    assert [c["label"] for c in clips] == ["q0", "q1A", "q1B", "q2A|A", "q2B|A", "q2A|B", "q2B|B"]
    assert [c["t0"] for c in clips] == [0.0, 5.0, 5.0, 10.0, 10.0, 10.0, 10.0]
    assert clips[4] == small_db.clip(2, 4)
    assert clips[4]["ego"][0] == clips[1]["ego"][-1]
    assert clips[4]["env"][0] == clips[1]["env"][-1]


def test_bad_indices_raise(small_db):
    with pytest.raises(IndexError):
        small_db.clip(40, 0)
    with pytest.raises(IndexError):
        small_db.clip(0, 7)


def test_subqueries_three_gives_fifteen_nodes():
    db = build_query_database(10, subqueries=3, seed=0)
    assert db.features.shape == (10, 15, 5)
    assert not near_duplicate_pairs(db.raw_features, db.feature_std, MIN_OPTION_DISTANCE).any()


def test_an_older_version_is_refused_with_a_clear_message(small_db, tmp_path):
    small_db.save(tmp_path / "q.npz")
    with np.load(tmp_path / "q.npz") as npz:
        content = {k: npz[k] for k in npz.files if k != "manoeuvre"}
    meta = json.loads(str(content["metadata"]))
    meta["version"] = 1
    content["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez_compressed(tmp_path / "v1.npz", **content)
    with pytest.raises(QueryDatabaseError, match="version 1.*rebuild it with `rdyn build-queries`"):
        QueryDatabase.load(tmp_path / "v1.npz")


def test_manoeuvre_labels_round_trip(small_db, tmp_path):
    from app.driving.sampling import MANOEUVRES

    assert small_db.manoeuvre.shape == (40, 7) and small_db.manoeuvre.dtype == np.int8
    assert small_db.manoeuvre.min() >= 0 and small_db.manoeuvre.max() < len(MANOEUVRES)
    small_db.save(tmp_path / "q.npz")
    loaded = QueryDatabase.load(tmp_path / "q.npz")
    np.testing.assert_array_equal(loaded.manoeuvre, small_db.manoeuvre)
    assert loaded.clip(1, 2)["manoeuvre"] == MANOEUVRES[small_db.manoeuvre[1, 2]]


def test_resimulated_features_equal_the_stored_ones(small_db):
    for q in (0, 17, 39):
        tree = small_db.tree_states(q)
        np.testing.assert_array_equal(tree.raw[0], small_db.raw_features[q])


def test_web_test_signature_still_builds():
    db = build_query_database(30, 2, 0)
    assert len(db) == 30 and db.drift_fraction > 0
