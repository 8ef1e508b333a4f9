"""Trajectory files of imported databases → ``rdyn-topdown/1`` clips (``app.worlds.base``).

A trajectory file is JSON or CSV. JSON: ``{"dt", "bounds", "scene", "agents": [{"id", "role",
"label"?, "shape", "fill"?, "states": [[x, y, heading], ...]}], "caption"?}``, the clip format
itself; ``dt``, ``bounds``, ``scene`` and each agent's ``role``/``label``/``shape``/``fill``
may instead come from the spec's ``topdown`` defaults (by agent id). CSV: a header with the
columns ``agent, t, x, y, heading`` (t in seconds, evenly spaced, the same times for every
agent; heading in radians), everything else from the spec's defaults.

Every problem is returned as a message naming the file and the field; nothing is raised.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from app.worlds.base import TOPDOWN_FORMAT

CSV_COLUMNS = ("agent", "t", "x", "y", "heading")
ROLES = ("ego", "other")
AGENT_STYLE = ("role", "label", "shape", "fill")
"""Agent keys the spec's defaults may give (by agent id)."""


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _points(points: object, least: int, field: str, errors: list[str]) -> None:
    if not isinstance(points, list) or len(points) < least:
        errors.append(f"{field}: needs a list of at least {least} [x, y] points")
        return
    for i, p in enumerate(points):
        if not (isinstance(p, list) and len(p) == 2 and all(_number(v) for v in p)):
            errors.append(f"{field}[{i}]: not an [x, y] pair of numbers")
            return


def _check_scene(scene: object, errors: list[str]) -> None:
    if not isinstance(scene, dict):
        errors.append("scene: needs {polygons: [...], lines: [...]}")
        return
    for key, least in (("polygons", 3), ("lines", 2)):
        items = scene.get(key, [])
        if not isinstance(items, list):
            errors.append(f"scene.{key}: needs a list")
            continue
        for i, item in enumerate(items):
            field = f"scene.{key}[{i}]"
            if not isinstance(item, dict) or not isinstance(item.get("kind"), str):
                errors.append(f"{field}: needs a 'kind' (text) and 'points'")
                continue
            _points(item.get("points"), least, f"{field}.points", errors)


def _check_shape(shape: object, field: str, errors: list[str]) -> None:
    kind = shape.get("kind") if isinstance(shape, dict) else None
    need = {"circle": ("radius",), "rect": ("length", "width")}.get(str(kind))
    if need is None:
        errors.append(f"{field}: needs kind 'circle' (radius) or 'rect' (length, width)")
        return
    for key in need:
        if not (_number(shape.get(key)) and shape[key] > 0):
            errors.append(f"{field}.{key}: needs a positive number")


def _check_agents(agents: object, errors: list[str]) -> None:
    if not isinstance(agents, list) or not agents:
        errors.append("agents: needs a non-empty list")
        return
    ids, rows = set(), set()
    for i, agent in enumerate(agents):
        field = f"agents[{i}]"
        if not isinstance(agent, dict):
            errors.append(f"{field}: needs an object")
            continue
        ident = agent.get("id")
        if not isinstance(ident, str) or not ident or ident in ids:
            errors.append(f"{field}.id: needs a unique non-empty text")
        ids.add(ident)
        field = f"agents[{i}] ({ident})"
        if agent.get("role") not in ROLES:
            errors.append(f"{field}.role: needs 'ego' or 'other'")
        _check_shape(agent.get("shape"), f"{field}.shape", errors)
        states = agent.get("states")
        if not isinstance(states, list) or len(states) < 2:
            errors.append(f"{field}.states: needs at least 2 [x, y, heading] rows")
            continue
        bad = [
            j
            for j, row in enumerate(states)
            if not (isinstance(row, list) and len(row) == 3 and all(map(_number, row)))
        ]
        if bad:
            errors.append(f"{field}.states[{bad[0]}]: not an [x, y, heading] row of numbers")
        rows.add(len(states))
    if sum(1 for a in agents if isinstance(a, dict) and a.get("role") == "ego") != 1:
        errors.append("agents: exactly one agent needs role 'ego'")
    if len(rows) > 1:
        errors.append(f"agents: every agent needs the same number of states ({sorted(rows)})")


def check_clip(clip: dict) -> list[str]:
    """Problems of an ``rdyn-topdown/1`` clip's content (dt, bounds, scene, agents, caption)."""
    errors: list[str] = []
    if not (_number(clip.get("dt")) and clip["dt"] > 0):
        errors.append("dt: needs a positive number of seconds per step")
    bounds = clip.get("bounds")
    if not (isinstance(bounds, list) and len(bounds) == 4 and all(map(_number, bounds))):
        errors.append("bounds: needs [x_min, y_min, x_max, y_max]")
    elif not (bounds[0] < bounds[2] and bounds[1] < bounds[3]):
        errors.append("bounds: needs x_min < x_max and y_min < y_max")
    _check_scene(clip.get("scene"), errors)
    _check_agents(clip.get("agents"), errors)
    if "caption" in clip and not isinstance(clip["caption"], str):
        errors.append("caption: needs a text")
    return errors


def _read_json(path: Path) -> tuple[dict, list[str]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return {}, [f"unreadable JSON ({exc})"]
    if not isinstance(data, dict):
        return {}, ["needs a JSON object"]
    return data, []


def _read_csv(path: Path) -> tuple[dict, list[str]]:
    """The agents' states and dt of a CSV trajectory file."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        return {}, [f"unreadable CSV ({exc})"]
    missing = [c for c in CSV_COLUMNS if not rows or c not in rows[0]]
    if missing:
        return {}, [f"columns: needs {', '.join(CSV_COLUMNS)} (missing {', '.join(missing)})"]
    series: dict[str, list[tuple[float, list[float]]]] = {}
    for line, row in enumerate(rows, start=2):
        try:
            t, x, y, h = (float(row[c]) for c in ("t", "x", "y", "heading"))
        except (TypeError, ValueError):
            return {}, [f"line {line}: t, x, y and heading need numbers"]
        if not all(map(math.isfinite, (t, x, y, h))):
            return {}, [f"line {line}: t, x, y and heading need finite numbers"]
        series.setdefault(row["agent"], []).append((t, [x, y, h]))
    times = {a: [t for t, _ in sorted(s)] for a, s in series.items()}
    first = next(iter(times.values()))
    if any(ts != first for ts in times.values()):
        return {}, ["t: every agent needs the same times"]
    steps = [b - a for a, b in zip(first, first[1:], strict=False)]
    if not steps or min(steps) <= 0 or max(steps) - min(steps) > 1e-6 * max(steps):
        return {}, ["t: needs at least 2 evenly spaced, increasing times per agent"]
    agents = [{"id": a, "states": [row for _, row in sorted(s)]} for a, s in series.items()]
    return {"dt": sum(steps) / len(steps), "agents": agents}, []


def topdown_clip(path: Path, defaults: dict) -> tuple[dict, list[str]]:
    """The ``rdyn-topdown/1`` clip of a trajectory file (JSON or CSV), with the spec's
    ``defaults`` (dt, bounds, scene, caption, and agents by id) filling what the file omits;
    (clip, problems), each problem naming the field."""
    if not path.is_file():
        return {}, ["no such file"]
    suffix = path.suffix.lower()
    if suffix not in (".json", ".csv"):
        return {}, [f"unknown trajectory type {suffix or '(none)'!r}; expected .json or .csv"]
    data, errors = (_read_json if suffix == ".json" else _read_csv)(path)
    if errors:
        return {}, errors
    clip = {"format": TOPDOWN_FORMAT}
    for key in ("dt", "bounds", "scene", "caption"):
        if key in data or key in defaults:
            clip[key] = data.get(key, defaults.get(key))
    clip.setdefault("scene", {"polygons": [], "lines": []})
    styles = defaults.get("agents") or {}
    agents = data.get("agents")
    if isinstance(agents, list):
        agents = [
            {**{k: v for k, v in (styles.get(a.get("id")) or {}).items() if k in AGENT_STYLE}, **a}
            if isinstance(a, dict)
            else a
            for a in agents
        ]
    clip["agents"] = agents
    errors = check_clip(clip)
    if errors:
        return {}, errors
    clip["steps"] = len(clip["agents"][0]["states"]) - 1
    return clip, []
