"""Query database (app.driving.querydb): determinism, distances and the near-duplicate filter,
families, checksums, storage and refused files, build settings and progress, views, clips."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest

from app.driving import querydb
from app.driving.dynamics import DT, INTERVALS, STEPS, in_collision
from app.driving.features import FEATURE_NAMES, feature_scaling, raw_features
from app.driving.querydb import (
    FILE_FORMAT,
    FILE_VERSION,
    MIN_OPTION_DISTANCE,
    QueryDatabase,
    QueryDatabaseError,
    build_query_database,
    near_duplicate_pairs,
    option_distance,
)
from app.driving.sampling import MANOEUVRES
from app.driving.scenarios import FAMILIES
from app.worlds.dbfile import content_checksum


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


# --- Near-duplicates and distances -------------------------------------------------------


def test_option_distance_known_value():
    std = np.array([1.0, 2.0, 0.5])
    a, b = np.array([1.0, 2.0, 3.0]), np.array([1.0, 0.0, 2.0])
    assert option_distance(a, b, std) == pytest.approx(math.hypot(1.0, 2.0))
    # Symmetric and zero for identical options, batched over leading axes.
    batch = option_distance(np.stack([a, b]), np.stack([b, b]), std)
    assert batch.tolist() == pytest.approx([math.hypot(1.0, 2.0), 0.0])


def test_near_duplicate_pairs_by_hand():
    std = np.ones(2)
    raw = np.zeros((2, 7, 2))
    raw[:, 1], raw[:, 2] = [0.0, 0.0], [1.0, 0.0]  # distance 1
    raw[:, 3], raw[:, 4] = [0.0, 0.0], [0.3, 0.4]  # distance 0.5
    raw[:, 5], raw[:, 6] = [0.0, 0.0], [0.0, 0.1]  # distance 0.1
    raw[1, 6] = [0.0, 2.0]
    bad = near_duplicate_pairs(raw, std, 0.5)
    assert bad.tolist() == [[False, False, True], [False, False, False]]
    assert near_duplicate_pairs(raw, std, 0.51).tolist() == [
        [False, True, True],
        [False, True, False],
    ]


# --- Checksums and refused files ----------------------------------------------------------


def test_content_checksum_depends_on_every_part():
    arrays = {"a": np.arange(4, dtype=np.int64), "b": np.ones((2, 2))}
    meta = {"format": "x", "version": 1}
    base = content_checksum(arrays, meta)
    assert base == content_checksum(dict(reversed(list(arrays.items()))), dict(meta))
    variants = [
        ({"a": np.arange(4, dtype=np.int32), "b": arrays["b"]}, meta),  # dtype
        ({"a": arrays["a"].reshape(2, 2), "b": arrays["b"]}, meta),  # shape
        ({"c": arrays["a"], "b": arrays["b"]}, meta),  # name
        ({"a": arrays["a"], "b": arrays["b"] * 2}, meta),  # bytes
        (arrays, {"format": "x", "version": 2}),  # metadata
    ]
    sums = {content_checksum(a, m) for a, m in variants}
    assert len(sums) == len(variants) and base not in sums
    assert len(base) == 64 and set(base) <= set("0123456789abcdef")


def _rewrite(src, dst, **changes):
    """Copy a database file, replacing arrays or metadata and re-signing it consistently."""
    with np.load(src, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in querydb._ARRAYS}
        meta = json.loads(str(npz["metadata"]))
    meta.update(changes.pop("meta", {}))
    arrays.update(changes)
    checksum = content_checksum(arrays, meta)
    np.savez(dst, **arrays, metadata=np.array(json.dumps(meta)), checksum=np.array(checksum))


@pytest.fixture(scope="module")
def saved(small_db, tmp_path_factory):
    path = tmp_path_factory.mktemp("db") / "q.npz"
    small_db.save(path)
    return path


def test_a_consistently_signed_file_of_other_constants_is_refused(saved, tmp_path):
    bad = tmp_path / "lanes.npz"
    _rewrite(saved, bad, meta={"lane_width": 0.2})
    with pytest.raises(QueryDatabaseError, match="other driving-world constants or features"):
        QueryDatabase.load(bad)
    ok = tmp_path / "same.npz"
    _rewrite(saved, ok)
    assert QueryDatabase.load(ok).checksum == QueryDatabase.load(saved).checksum


def test_a_file_with_other_family_names_is_refused(saved, tmp_path):
    bad = tmp_path / "names.npz"
    _rewrite(saved, bad, meta={"families": list(reversed(FAMILIES))})
    with pytest.raises(QueryDatabaseError, match="other driving-world constants"):
        QueryDatabase.load(bad)


@pytest.mark.parametrize("metadata", ['["not", "a", "dict"]', '{"format": "other"}'])
def test_metadata_of_another_format_is_refused(tmp_path, metadata):
    path = tmp_path / "other.npz"
    np.savez(path, metadata=np.array(metadata), checksum=np.array("0"))
    with pytest.raises(QueryDatabaseError, match=f"not a query database file \\({FILE_FORMAT}\\)"):
        QueryDatabase.load(path)


def test_a_file_missing_an_array_is_unreadable(saved, tmp_path):
    with np.load(saved, allow_pickle=False) as npz:
        keep = {k: npz[k] for k in npz.files if k != "controls"}
    path = tmp_path / "partial.npz"
    np.savez(path, **keep)
    with pytest.raises(QueryDatabaseError, match="unreadable query database"):
        QueryDatabase.load(path)


def test_a_missing_file_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError):
        QueryDatabase.load(tmp_path / "nowhere.npz")


def test_the_file_records_format_version_and_settings(saved, small_db):
    with np.load(saved, allow_pickle=False) as npz:
        meta = json.loads(str(npz["metadata"]))
        assert str(npz["checksum"]) == small_db.checksum
    assert meta["format"] == FILE_FORMAT and meta["version"] == FILE_VERSION
    assert meta["subqueries"] == 2 and meta["seed"] == 11
    assert meta["manoeuvres"] == list(MANOEUVRES) and meta["families"] == list(FAMILIES)
    assert meta["steps"] == STEPS and meta["intervals"] == INTERVALS and meta["dt"] == DT


# --- Building ------------------------------------------------------------------------------


@pytest.mark.parametrize("n, s", [(0, 2), (3, 0), (-1, 1)])
def test_build_refuses_empty_databases(n, s):
    with pytest.raises(ValueError, match="need n >= 1 queries and subqueries >= 1"):
        build_query_database(n, subqueries=s)


def test_build_reports_progress_and_records_its_settings():
    messages: list[str] = []
    db = build_query_database(
        6,
        subqueries=1,
        seed=5,
        min_option_distance=0.3,
        drift_fraction=0.2,
        progress=messages.append,
    )
    assert messages[0] == "simulating 6 queries x 3 segments"
    assert all(isinstance(m, str) for m in messages)
    assert (db.seed, db.subqueries, db.min_option_distance, db.drift_fraction) == (5, 1, 0.3, 0.2)
    assert len(db) == 6 and db.n_nodes == 3
    # The settings are part of the checksum.
    other = build_query_database(
        6, subqueries=1, seed=5, min_option_distance=0.3, drift_fraction=0.0
    )
    assert other.checksum != db.checksum


def test_an_unreachable_distance_gives_up_with_a_clear_error(monkeypatch):
    monkeypatch.setattr(querydb, "MAX_REDRAW_ROUNDS", 2)
    messages: list[str] = []
    with pytest.raises(RuntimeError, match="near-duplicates remain after 2 redraw rounds"):
        build_query_database(
            3, subqueries=1, seed=0, min_option_distance=1e6, progress=messages.append
        )
    redraws = [m for m in messages if m.startswith("redraw round")]
    assert redraws == [
        "redraw round 1: 3 near-duplicate sub-queries",
        "redraw round 2: 3 near-duplicate sub-queries",
    ]


def test_database_views(small_db):
    assert list(small_db.scenario_families) == [FAMILIES[f] for f in small_db.family]
    scen = small_db.scenarios
    assert len(scen) == len(small_db)
    np.testing.assert_array_equal(scen.ego0, small_db.ego_initial)
    np.testing.assert_array_equal(scen.params, small_db.scenario_params)
    ego, env = small_db.segment_states(3, 6)
    tree = small_db.tree_states(3)
    np.testing.assert_array_equal(ego, tree.ego_states[0, 6])
    np.testing.assert_array_equal(env, tree.env_states[0, 6])
    np.testing.assert_allclose(raw_features(ego, env), small_db.raw_features[3, 6], atol=1e-12)
    with pytest.raises(IndexError, match=r"node 7 out of range \[0, 7\)"):
        small_db.segment_states(0, 7)
    with pytest.raises(IndexError, match=r"query index -1 out of range \[0, 40\)"):
        small_db.tree_states(-1)
