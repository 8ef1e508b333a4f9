"""Heap order of query trees and continuity of every continuation."""

from __future__ import annotations

import numpy as np

from app.driving.features import raw_features
from app.driving.tree import level, level_nodes, n_nodes, node_label, parent, path_to


def test_heap_order_helpers():
    assert [n_nodes(s) for s in (1, 2, 3)] == [3, 7, 15]
    assert [parent(n) for n in range(1, 7)] == [0, 0, 1, 1, 2, 2]
    assert [level(n) for n in range(7)] == [0, 1, 1, 2, 2, 2, 2]
    assert list(level_nodes(2)) == [3, 4, 5, 6]
    assert path_to(5) == [0, 2, 5]
    labels = [node_label(n) for n in range(7)]
    assert labels == ["q0", "q1A", "q1B", "q2A|A", "q2B|A", "q2A|B", "q2B|B"]


def test_every_continuation_starts_where_its_parent_ends(small_db):
    """Ego and environment car alike, over the whole database."""
    for q in range(len(small_db)):
        tree = small_db.tree_states(q)
        ego, env = tree.ego_states[0], tree.env_states[0]
        np.testing.assert_array_equal(ego[0, 0], small_db.ego_initial[q])
        np.testing.assert_array_equal(env[0, 0], small_db.env_initial[q])
        for node in range(1, small_db.n_nodes):
            np.testing.assert_array_equal(ego[node, 0], ego[parent(node), -1])
            np.testing.assert_array_equal(env[node, 0], env[parent(node), -1])
        # Both options of a sub-query start from the same state, and differ afterwards.
        for p in range(small_db.n_nodes // 2):
            assert not np.array_equal(ego[2 * p + 1, -1], ego[2 * p + 2, -1])


def test_stored_features_are_recreated_exactly_from_stored_parameters(small_db):
    for q in (0, 7, len(small_db) - 1):
        tree = small_db.tree_states(q)
        recomputed = raw_features(tree.ego_states[0], tree.env_states[0])
        np.testing.assert_allclose(recomputed, small_db.raw_features[q], rtol=0, atol=1e-12)
