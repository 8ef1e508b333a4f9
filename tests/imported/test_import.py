"""rdyn import-queries: the round trip, every class of error, the checksum over media bytes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.imported.database import ImportedDatabase, ImportedDatabaseError
from app.worlds.base import MEDIA_FORMAT, TOPDOWN_FORMAT, QueryDb
from app.worlds.registry import get_world, load_query_database
from tests.imported.conftest import tiny_spec, trajectory, write_frames, write_spec

ROOT = Path(__file__).resolve().parents[2]


def test_round_trip(imported, tmp_path: Path) -> None:
    db = imported()
    assert isinstance(db, QueryDb) and db.world == "imported"
    assert (len(db), db.n_nodes, db.subqueries) == (3, 3, 1)
    assert db.feature_names == ("gain", "care") and db.text == {"agent": "the bot"}
    raw = np.array([[[0, 0], [2, 1], [1, 3]], [[0.5, 0.5]] * 3, [[0, 1], [1, 0], [0.5, 0.5]]])
    np.testing.assert_array_equal(db.raw_features, raw)
    flat = raw.reshape(-1, 2)
    np.testing.assert_allclose(db.features, (raw - flat.mean(0)) / flat.std(0))
    first = db.query_clips(0)
    assert [c["format"] for c in first] == [TOPDOWN_FORMAT] * 3
    assert [c["label"] for c in first] == ["q0", "q1A", "q1B"]
    assert [c["t0"] for c in first] == [0.0, 0.4, 0.4]  # 4 steps of 0.1 s before each option
    bot = first[1]["agents"][0]  # from the CSV, styled by the spec's topdown.agents
    assert bot["id"] == "bot" and bot["role"] == "ego" and bot["shape"]["radius"] == 0.2
    assert bot["states"][0] == [0.4, 0.5, 0.0] and first[1]["steps"] == 4
    assert first[2]["scene"] == tiny_spec(tmp_path / "x")["topdown"]["scene"]
    assert first[1]["features"]["raw"] == [2.0, 1.0]
    frames = db.clip(1, 2)
    assert frames["format"] == MEDIA_FORMAT and frames["kind"] == "images"
    assert frames["frames"] == [f"/media/{db.checksum}/frames/n2/f{i}.png" for i in range(3)]
    assert (frames["width"], frames["height"], frames["dt"], frames["steps"]) == (16, 12, 0.2, 3)
    assert db.media_folder == (tmp_path / "task").resolve()
    assert json.loads(json.dumps(db.query_clips(2)))  # JSON-able
    again = load_query_database(tmp_path / "db.npz")  # the registry dispatches on "world"
    assert isinstance(again, ImportedDatabase) and again.checksum == db.checksum
    assert get_world("imported").attention_checks is False


def test_video_node_and_cli_entry(imported, tmp_path: Path, capsys) -> None:
    db = imported(video=True)
    clip = db.clip(2, 0)
    assert clip["kind"] == "video" and clip["src"] == f"/media/{db.checksum}/clip.webm"
    assert (clip["steps"], clip["fps"], clip["width"]) == (6, 10, 32)
    spec = tmp_path / "task" / "spec.yaml"
    assert main(["import-queries", str(spec), "--out", str(tmp_path / "same.npz")]) == 0
    assert ImportedDatabase.load(tmp_path / "same.npz").checksum == db.checksum
    assert "3 queries x 3 clips" in capsys.readouterr().out


def test_example_imports(tmp_path: Path) -> None:
    spec = ROOT / "examples" / "imported-task" / "spec.yaml"
    assert main(["import-queries", str(spec), "--out", str(tmp_path / "x.npz")]) == 0
    db = ImportedDatabase.load(tmp_path / "x.npz")
    assert (len(db), db.n_nodes, len(db.feature_names)) == (6, 7, 4)
    assert {c["format"] for q in range(6) for c in db.query_clips(q)} == {
        TOPDOWN_FORMAT,
        MEDIA_FORMAT,
    }


def _bad(spec: dict) -> None:
    """One problem of every class, in one spec."""
    queries = spec["queries"]
    queries[0]["nodes"][1]["features"] = [1.0, 2.0, 3.0]  # wrong count
    queries[0]["nodes"][2]["trajectory"] = "traj/missing.json"  # no such file
    queries[1][0]["images"] = "frames/nowhere"  # no such folder
    queries[1][1]["fps"] = -1  # bad number
    queries[1][2]["images"] = ["../outside.png"]  # outside the spec's folder
    queries[2]["nodes"][0] = {"features": [0, 0], "video": "traj/a.json", "duration": 1}
    queries[2]["nodes"][1]["trajectory"] = "traj/bad.json"  # two egos, short states
    queries[2]["nodes"][2]["colour"] = "red"  # unknown field
    queries.append({"nodes": [{"features": [0, 0], "trajectory": "traj/a.json"}]})  # 1 node
    spec["features"][1] = "gain"  # a duplicate name


ERRORS = [
    "spec.yaml: features: names must be distinct",
    "spec.yaml: query 0, node 1 (q1A): features has 3 values, the world has 2 features",
    "spec.yaml: query 0, node 2 (q1B): trajectory: traj/missing.json: no such file",
    "spec.yaml: query 1, node 0 (q0): images: frames/nowhere: no such folder",
    "spec.yaml: query 1, node 1 (q1A): fps: needs a positive number",
    "spec.yaml: query 1, node 2 (q1B): images[0]: ../outside.png lies outside the spec's folder",
    "spec.yaml: query 2, node 0 (q0): video: traj/a.json: unknown type '.json'",
    "traj/bad.json (query 2, node 1 q1A): agents: exactly one agent needs role 'ego'",
    "traj/bad.json (query 2, node 1 q1A): agents[0] (bot).states: needs at least 2",
    "spec.yaml: query 2, node 2 (q1B): colour: unknown field",
    "spec.yaml: query 3: nodes: has 1 nodes, 1 subqueries need 2^2 - 1 = 3",
]


def test_every_error_is_listed_and_nothing_is_written(tmp_path: Path, capsys) -> None:
    spec = tiny_spec(tmp_path / "task")
    _bad(spec)
    bad = {
        "agents": [
            {
                "id": "bot",
                "role": "ego",
                "shape": {"kind": "circle", "radius": 1},
                "states": [[0, 0, 0]],
            },
            {
                "id": "b",
                "role": "ego",
                "shape": {"kind": "circle", "radius": 1},
                "states": [[0, 0, 0]],
            },
        ]
    }
    (tmp_path / "task" / "traj" / "bad.json").write_text(json.dumps(bad))
    path = write_spec(tmp_path / "task", spec)
    out = tmp_path / "db.npz"
    out.write_bytes(b"the old file")
    assert main(["import-queries", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    for line in ERRORS:
        assert line in err, f"missing: {line}\n{err}"
    assert out.read_bytes() == b"the old file"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.npz", "task"]  # no temp file


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("title: [", "spec.yaml: not valid YAML"),
        ("- 1\n", "spec.yaml: needs a mapping"),
        ("title: t\nsubqueries: 0\nfeatures: []\nqueries: []\n", "subqueries: needs a whole"),
    ],
)
def test_unreadable_specs(tmp_path: Path, capsys, text: str, message: str) -> None:
    (tmp_path / "spec.yaml").write_text(text)
    assert (
        main(["import-queries", str(tmp_path / "spec.yaml"), "--out", str(tmp_path / "o.npz")]) == 2
    )
    assert message in capsys.readouterr().err and not (tmp_path / "o.npz").exists()


def test_json_spec_and_bad_out(tmp_path: Path, capsys) -> None:
    path = write_spec(tmp_path / "task", tiny_spec(tmp_path / "task"), "spec.json")
    assert main(["import-queries", str(path), "--out", str(tmp_path / "db.txt")]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["import-queries", str(path), "--out", str(tmp_path / "db.npz")]) == 0


def test_checksum_covers_media_bytes(imported, tmp_path: Path) -> None:
    before = imported().checksum
    assert imported().checksum == before  # the same files: the same database
    frames = tmp_path / "task" / "frames" / "n1"
    changed = imported(edit=lambda _spec: write_frames(frames, 3, 121))  # one pixel value
    assert changed.checksum != before
    np.testing.assert_array_equal(changed.raw_features, imported().raw_features)


def test_load_refuses_modified_and_foreign_files(imported, tmp_path: Path) -> None:
    imported()
    data = dict(np.load(tmp_path / "db.npz"))
    data["raw_features"] = data["raw_features"] + 1
    np.savez(tmp_path / "changed.npz", **data)
    with pytest.raises(ImportedDatabaseError, match="changed.npz: checksum mismatch"):
        ImportedDatabase.load(tmp_path / "changed.npz")
    meta = json.loads(str(data["metadata"]))
    del meta["world"]
    np.savez(tmp_path / "driving.npz", **{**data, "metadata": np.array(json.dumps(meta))})
    with pytest.raises(ImportedDatabaseError, match="of the 'driving' world"):
        ImportedDatabase.load(tmp_path / "driving.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ImportedDatabaseError, match="junk.npz: unreadable"):
        ImportedDatabase.load(tmp_path / "junk.npz")


def test_moved_database_keeps_its_media_folder(imported, tmp_path: Path) -> None:
    imported()
    (tmp_path / "sub").mkdir()
    shutil.copy(tmp_path / "db.npz", tmp_path / "sub" / "db.npz")  # relative: a copy elsewhere
    moved = ImportedDatabase.load(tmp_path / "sub" / "db.npz")
    assert moved.media_folder == (tmp_path / "sub" / "task").resolve()


TOML = """
title = "TOML task"
subqueries = 1
features = [{name = "gain", scale = 1.0, mean = 1.0}, {name = "care", scale = 2.0}]
scaling = "given"
[topdown]
dt = 0.1
bounds = [0, 0, 4, 2]
[topdown.agents.bot]
role = "ego"
shape = {kind = "circle", radius = 0.2}
[topdown.agents.person]
role = "other"
shape = {kind = "rect", length = 0.4, width = 0.2}
[[queries]]
nodes = [
  {features = [0, 1], trajectory = "traj/a.json"},
  {features = [1, 0], trajectory = "traj/a.json"},
  {features = [2, 2], trajectory = "traj/a.json"},
]
"""


def test_toml_spec_with_given_scaling(tmp_path: Path) -> None:
    (tmp_path / "traj").mkdir()
    (tmp_path / "traj" / "a.json").write_text(json.dumps(trajectory(0.0)))
    (tmp_path / "spec.toml").write_text(TOML)
    assert (
        main(["import-queries", str(tmp_path / "spec.toml"), "--out", str(tmp_path / "t.npz")]) == 0
    )
    db = ImportedDatabase.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(db.features[0], [[-1.0, 0.5], [0.0, 0.0], [1.0, 1.0]])
    assert db.clip(0, 0)["scene"] == {"polygons": [], "lines": []}  # no scene given
