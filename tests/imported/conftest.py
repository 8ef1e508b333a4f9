"""Tiny imported worlds built in each test: trajectory files, PNG frames and a WebM video."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from app.imported.cli import import_queries
from app.imported.database import ImportedDatabase

SCENE = {"polygons": [{"points": [[0, 0], [4, 0], [4, 2]], "kind": "floor"}], "lines": []}
AGENTS = {
    "bot": {"role": "ego", "label": "you", "shape": {"kind": "circle", "radius": 0.2}},
    "person": {"role": "other", "shape": {"kind": "circle", "radius": 0.2}},
}


def trajectory(x0: float, steps: int = 4) -> dict:
    """A JSON trajectory file's content: one agent moving right, one standing."""
    bot = [[x0 + 0.1 * i, 1.0, 0.0] for i in range(steps + 1)]
    other = {
        "id": "person",
        "role": "other",
        "shape": {"kind": "rect", "length": 0.4, "width": 0.2},
        "states": [[3.0, 1.5, 1.57]] * (steps + 1),
    }
    return {"agents": [{"id": "bot", "states": bot}, other]}


def write_frames(folder: Path, n: int, colour: int) -> None:
    """n PNG frames of 16 × 12 pixels."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.new("RGB", (16, 12), (colour, 10 * i, 0)).save(folder / f"f{i}.png")


def write_video(path: Path, frames: int = 6, fps: int = 10, size: tuple[int, int] = (32, 24)):
    """A WebM (VP8) video of ``frames`` grey frames (PyAV, a test dependency)."""
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libvpx", rate=fps)
        stream.width, stream.height, stream.pix_fmt = size[0], size[1], "yuv420p"
        for i in range(frames):
            img = np.full((size[1], size[0], 3), 20 * i, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def tiny_spec(folder: Path, *, video: bool = False) -> dict:
    """A spec with s = 1 (3 nodes per query) and 3 queries: query 0 trajectories (JSON and
    CSV), query 1 image sequences, query 2 trajectories (or a video at node 0 with ``video``).
    Writes its files into ``folder``; returns the spec (not yet written)."""
    (folder / "traj").mkdir(parents=True, exist_ok=True)
    for name, x0 in (("a", 0.0), ("b", 0.4), ("c", 0.5), ("d", 1.0), ("e", 1.1), ("f", 1.4)):
        (folder / "traj" / f"{name}.json").write_text(json.dumps(trajectory(x0)))
    lines = ["agent,t,x,y,heading"]
    lines += [f"bot,{0.1 * i:.1f},{0.4 + 0.1 * i:.2f},0.5,0.0" for i in range(5)]
    lines += [f"person,{0.1 * i:.1f},3.0,1.5,1.57" for i in range(5)]
    (folder / "traj" / "b.csv").write_text("\n".join(lines) + "\n")
    for n, colour in enumerate((50, 120, 200)):
        write_frames(folder / "frames" / f"n{n}", 3, colour)
    third = [
        {"features": [0.0, 1.0], "trajectory": "traj/d.json"},
        {"features": [1.0, 0.0], "trajectory": "traj/e.json"},
        {"features": [0.5, 0.5], "trajectory": "traj/f.json"},
    ]
    if video:
        write_video(folder / "clip.webm")
        third[0] = {"features": [0.0, 1.0], "video": "clip.webm", "duration": 0.6}
    return {
        "title": "Tiny task",
        "subqueries": 1,
        "features": ["gain", {"name": "care", "description": "how careful"}],
        "text": {"agent": "the bot"},
        "topdown": {"dt": 0.1, "bounds": [0, 0, 4, 2], "scene": SCENE, "agents": AGENTS},
        "media": {"fps": 10, "width": 32, "height": 24},
        "queries": [
            {
                "nodes": [
                    {"features": [0.0, 0.0], "trajectory": "traj/a.json"},
                    {"features": [2.0, 1.0], "trajectory": "traj/b.csv"},
                    {"features": [1.0, 3.0], "trajectory": "traj/c.json"},
                ]
            },
            [{"features": [0.5, 0.5], "images": f"frames/n{n}", "fps": 5} for n in range(3)],
            {"nodes": third},
        ],
    }


def write_spec(folder: Path, spec: dict, name: str = "spec.yaml") -> Path:
    path = folder / name
    if name.endswith(".json"):
        path.write_text(json.dumps(spec))
    else:
        path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def import_tiny(
    folder: Path, *, video: bool = False, edit: Callable[[dict], None] | None = None
) -> ImportedDatabase:
    """Import a tiny spec (``tiny_spec``, changed by ``edit``) in ``folder``/task into
    ``folder``/db.npz."""
    spec = tiny_spec(folder / "task", video=video)
    if edit is not None:
        edit(spec)
    path = write_spec(folder / "task", spec)
    assert import_queries([str(path), "--out", str(folder / "db.npz")]) == 0
    return ImportedDatabase.load(folder / "db.npz")


@pytest.fixture
def imported(tmp_path: Path) -> Callable[..., ImportedDatabase]:
    """``import_tiny`` into tmp_path."""
    return lambda **kw: import_tiny(tmp_path, **kw)
