"""Navigation clips follow the documented ``rdyn-topdown/1`` format (app/worlds/base.py)."""

from __future__ import annotations

import json
import numbers

from app.navigation.simulate import FEATURE_NAMES
from app.worlds.base import TOPDOWN_FORMAT


def _points(points) -> bool:
    return len(points) >= 2 and all(
        len(p) == 2 and all(isinstance(v, numbers.Real) for v in p) for p in points
    )


def validate_topdown(clip: dict) -> None:
    """Assert the documented keys and shapes of an ``rdyn-topdown/1`` clip."""
    assert clip["format"] == TOPDOWN_FORMAT
    assert clip["dt"] > 0 and isinstance(clip["steps"], int) and clip["steps"] > 0
    assert isinstance(clip["t0"], numbers.Real)
    x0, y0, x1, y1 = clip["bounds"]
    assert x0 < x1 and y0 < y1
    scene = clip["scene"]
    for poly in scene["polygons"]:
        assert _points(poly["points"]) and isinstance(poly["kind"], str)
    for line in scene["lines"]:
        assert _points(line["points"]) and isinstance(line["kind"], str)
    roles = [a["role"] for a in clip["agents"]]
    assert roles.count("ego") == 1 and set(roles) <= {"ego", "other"}
    assert len({a["id"] for a in clip["agents"]}) == len(roles)
    for agent in clip["agents"]:
        shape = agent["shape"]
        assert shape["kind"] in ("circle", "rect")
        assert shape["radius"] > 0 if shape["kind"] == "circle" else shape["length"] > 0
        assert len(agent["states"]) == clip["steps"] + 1
        assert all(len(s) == 3 for s in agent["states"])
    names = clip["features"]["names"]
    assert len(clip["features"]["raw"]) == len(clip["features"]["scaled"]) == len(names)


def test_clips_validate_and_are_small(nav_db):
    for clip in nav_db.query_clips(0):
        validate_topdown(clip)
        assert json.loads(json.dumps(clip)) == clip
        assert len(json.dumps(clip)) < 8000
        ego = next(a for a in clip["agents"] if a["role"] == "ego")
        assert ego["label"] == "you" and ego["id"] == "robot"
        assert clip["features"]["names"] == list(FEATURE_NAMES)
        assert {"query", "node", "label"} <= set(clip)
        values = [v for a in clip["agents"] for s in a["states"] for v in s]
        assert all(round(v, 3) == v for v in values)
