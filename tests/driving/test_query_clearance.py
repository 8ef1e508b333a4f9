"""The footprint gap query clips keep is a build setting (issue 27 item 11: with 0.01 some
clips look like touching), recorded in the file; the default 0.01 builds the databases of
before, checksum included, and older files load as 0.01."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from app.driving.quality import segment_quality
from app.driving.querydb import (
    LEGACY_CLEARANCE,
    QUERY_CLEARANCE,
    QueryDatabase,
    build_query_database,
)


def gaps(db: QueryDatabase) -> np.ndarray:
    """The smallest footprint gap of every segment, (N, nodes)."""
    out = []
    for q in range(len(db)):
        tree = db.tree_states(q)
        out.append(segment_quality(tree.ego_states[0], tree.env_states[0])["min_gap"])
    return np.array(out)


def test_a_new_database_keeps_the_cars_0_03_apart_and_says_so(tmp_path):
    db = build_query_database(40, 2, 11)
    assert db.min_clearance == QUERY_CLEARANCE == 0.03
    assert gaps(db).min() >= 0.03
    db.save(tmp_path / "q.npz")
    with zipfile.ZipFile(tmp_path / "q.npz") as z:
        meta = json.loads(np.load(z.open("metadata.npy")).item())
    assert meta["min_clearance"] == 0.03
    again = QueryDatabase.load(tmp_path / "q.npz")
    assert again.min_clearance == 0.03 and again.checksum == db.checksum


def test_the_legacy_clearance_builds_the_old_database_and_old_files_load(tmp_path):
    """With 0.01 the metadata has no min_clearance key, as files before the setting had: the
    same queries as before and the same checksum (on 2026-12-25 the default database rebuilt
    with 0.01 had the checksum of the file built before, ``ebbc4c8d…``). Some segment comes
    closer than 0.03."""
    old = build_query_database(40, 2, 11, min_clearance=LEGACY_CLEARANCE)
    assert old.min_clearance == LEGACY_CLEARANCE and "min_clearance" not in old._metadata()
    assert gaps(old).min() < 0.03 <= gaps(build_query_database(40, 2, 11)).min()
    old.save(tmp_path / "old.npz")
    loaded = QueryDatabase.load(tmp_path / "old.npz")
    assert loaded.min_clearance == LEGACY_CLEARANCE and loaded.checksum == old.checksum


@pytest.mark.parametrize("bad", [-0.01, 1.0, float("nan")])
def test_a_bad_clearance_is_refused(bad, tmp_path):
    from app.cli import main

    with pytest.raises(ValueError, match="min_clearance"):
        build_query_database(5, 2, 0, min_clearance=bad)
    out = tmp_path / "q.npz"
    assert main(["build-queries", "--n", "5", "--min-clearance", str(bad), "--out", str(out)]) == 2
    assert not out.exists()
