"""The import spec (``rdyn import-queries SPEC``): a lab's world described in one file.

A spec is YAML (``.yaml``/``.yml``), JSON (``.json``) or TOML (``.toml``); the format is in
``docs/worlds.md`` ("Your own task"). Paths in it are relative to the spec's folder, which is
the database's media folder: every file a clip plays must lie inside it. :func:`read_spec`
checks everything, collects every problem as a message naming the file, the query, the node
and the field, and returns the checked parts or raises :class:`SpecError` listing them all.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from app.driving.tree import n_nodes, node_label
from app.imported.media_files import IMAGE_SUFFIXES, VIDEO_SUFFIXES, check_media, image_size
from app.imported.trajectories import topdown_clip
from app.worlds.base import MEDIA_FORMAT

SCALINGS = ("standardise", "none", "given")
"""``standardise``: (φ − mean) / std over every node, like driving's; ``none``: φ as given;
``given``: each feature's own ``scale`` (and ``mean``, default 0)."""
TOP_KEYS = {
    "title",
    "description",
    "subqueries",
    "features",
    "scaling",
    "text",
    "topdown",
    "media",
    "queries",
}
NODE_KEYS = {"features", "trajectory", "video", "images", "fps", "duration", "width", "height"}
SOURCES = ("trajectory", "video", "images")
TEXT_KEYS = (
    *("agent", "task", "instructions", "rating_prompt", "preparing", "public_title"),
    *("question", "legend_ego", "legend_other", "rating_heading", "rating_item"),
)
"""The world words a spec's ``text`` may set (``app.worlds.base.World.text``)."""
MAX_SUBQUERIES = 6


class SpecError(ValueError):
    """A spec with problems; ``errors`` lists every one (each names file, node and field)."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("\n".join(errors))
        self.errors = errors


@dataclass
class Spec:
    """The checked content of a spec: metadata, raw features (N, nodes, d), the clip sources
    (per query, per node: a clip without features, media paths relative to ``folder``) and the
    media files used (relative paths, sorted)."""

    folder: Path
    title: str
    description: str
    subqueries: int
    feature_names: tuple[str, ...]
    feature_info: list[dict]
    scaling: str
    text: dict[str, str]
    raw_features: np.ndarray
    sources: list[list[dict]]
    media: list[str] = field(default_factory=list)


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def load_file(path: Path) -> dict:
    """The spec file's content as a dict (SpecError naming the file if unreadable)."""
    try:
        text = path.read_text(encoding="utf-8")
        suffix = path.suffix.lower()
        if suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix == ".toml":
            data = tomllib.loads(text)
        else:
            raise SpecError([f"{path.name}: unknown spec type; use .yaml, .yml, .json or .toml"])
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError([f"{path}: unreadable ({exc})"]) from exc
    except (yaml.YAMLError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SpecError([f"{path.name}: not valid {path.suffix[1:].upper()} ({exc})"]) from exc
    if not isinstance(data, dict):
        raise SpecError([f"{path.name}: needs a mapping of title, features, queries, ..."])
    return data


def _features(data: dict, name: str, errors: list[str]) -> list[dict]:
    items = data.get("features")
    if not isinstance(items, list) or not items:
        errors.append(f"{name}: features: needs a non-empty list of feature names")
        return []
    out = []
    for i, item in enumerate(items):
        info = {"name": item} if isinstance(item, str) else item
        if not isinstance(info, dict) or not isinstance(info.get("name"), str) or not info["name"]:
            errors.append(f"{name}: features[{i}]: needs a name (text)")
            continue
        for key in ("scale", "mean"):
            if key in info and not (_number(info[key]) and (key == "mean" or info[key] > 0)):
                errors.append(
                    f"{name}: features[{i}] ({info['name']}).{key}: needs a number"
                    + (" > 0" if key == "scale" else "")
                )
        out.append(info)
    names = [f["name"] for f in out]
    if len(set(names)) < len(names):
        errors.append(f"{name}: features: names must be distinct ({', '.join(names)})")
    return out


def _header(data: dict, name: str, errors: list[str]) -> dict:
    """The spec's top-level fields, checked."""
    for key in sorted(set(data) - TOP_KEYS):
        errors.append(f"{name}: {key}: unknown field; the fields are {', '.join(sorted(TOP_KEYS))}")
    title = data.get("title")
    if not isinstance(title, str) or not title.strip():
        errors.append(f"{name}: title: needs a text")
    s = data.get("subqueries")
    if not (isinstance(s, int) and not isinstance(s, bool) and 1 <= s <= MAX_SUBQUERIES):
        errors.append(f"{name}: subqueries: needs a whole number from 1 to {MAX_SUBQUERIES}")
        s = None
    features = _features(data, name, errors)
    scaling = data.get("scaling", "standardise")
    if scaling not in SCALINGS:
        errors.append(f"{name}: scaling: needs one of {', '.join(SCALINGS)}")
    elif scaling == "given" and any("scale" not in f for f in features):
        errors.append(f"{name}: scaling: 'given' needs a scale for every feature")
    text = data.get("text", {})
    if not isinstance(text, dict) or any(
        k not in TEXT_KEYS or not isinstance(v, str) for k, v in text.items()
    ):
        errors.append(f"{name}: text: needs texts for some of {', '.join(TEXT_KEYS)}")
        text = {}
    for key in ("topdown", "media"):
        if not isinstance(data.get(key, {}), dict):
            errors.append(f"{name}: {key}: needs a mapping of defaults")
    description = data.get("description", "")
    if not isinstance(description, str):
        errors.append(f"{name}: description: needs a text")
    return {
        "title": title,
        "subqueries": s,
        "features": features,
        "scaling": scaling,
        "text": text,
        "description": description if isinstance(description, str) else "",
    }


class _Reader:
    """Checks the nodes of a spec, collecting errors and the media files used."""

    def __init__(self, path: Path, data: dict, header: dict) -> None:
        self.folder = path.parent.resolve()
        self.name = path.name
        self.header = header
        self.topdown = data.get("topdown") if isinstance(data.get("topdown"), dict) else {}
        self.media_defaults = data.get("media") if isinstance(data.get("media"), dict) else {}
        self.errors: list[str] = []
        self.media: set[str] = set()

    def _file(self, value: object, where: str, key: str) -> Path | None:
        """A path inside the spec's folder, or None (error recorded)."""
        if not isinstance(value, str) or not value:
            self.errors.append(f"{where}: {key}: needs a file name (text)")
            return None
        path = (self.folder / value).resolve()
        if not path.is_relative_to(self.folder):
            self.errors.append(f"{where}: {key}: {value} lies outside the spec's folder")
            return None
        return path

    def _rel(self, path: Path) -> str:
        return path.relative_to(self.folder).as_posix()

    def node(self, q: int, n: int, node: object, d: int) -> tuple[list[float] | None, dict]:
        where = f"{self.name}: query {q}, node {n} ({node_label(n)})"
        if not isinstance(node, dict):
            self.errors.append(f"{where}: needs a mapping with features and a clip")
            return None, {}
        for key in sorted(set(node) - NODE_KEYS):
            self.errors.append(
                f"{where}: {key}: unknown field; the fields are {', '.join(sorted(NODE_KEYS))}"
            )
        feats = node.get("features")
        if not isinstance(feats, list) or not all(map(_number, feats)):
            self.errors.append(f"{where}: features: needs a list of {d} numbers")
            feats = None
        elif len(feats) != d:
            self.errors.append(
                f"{where}: features has {len(feats)} values, the world has {d} features"
            )
            feats = None
        given = [k for k in SOURCES if k in node]
        if len(given) != 1:
            self.errors.append(
                f"{where}: needs exactly one of {', '.join(SOURCES)} ({len(given)} given)"
            )
            return feats, {}
        source = getattr(self, f"_{given[0]}")(node, where, q, n)
        return feats, source

    def _trajectory(self, node: dict, where: str, q: int, n: int) -> dict:
        path = self._file(node["trajectory"], where, "trajectory")
        if path is None:
            return {}
        if not path.is_file():
            self.errors.append(f"{where}: trajectory: {node['trajectory']}: no such file")
            return {}
        clip, problems = topdown_clip(path, self.topdown)
        rel = node["trajectory"]
        self.errors.extend(f"{rel} (query {q}, node {n} {node_label(n)}): {p}" for p in problems)
        return clip

    def _setting(self, node: dict, key: str, where: str) -> float | None:
        value = node.get(key, self.media_defaults.get(key))
        if not (_number(value) and value > 0):
            self.errors.append(f"{where}: {key}: needs a positive number (here or in media)")
            return None
        return float(value)

    def _video(self, node: dict, where: str, q: int, n: int) -> dict:
        path = self._file(node["video"], where, "video")
        fps, duration = self._setting(node, "fps", where), self._setting(node, "duration", where)
        width, height = self._setting(node, "width", where), self._setting(node, "height", where)
        if path is None:
            return {}
        problem = check_media(path, VIDEO_SUFFIXES)
        if problem:
            self.errors.append(f"{where}: video: {node['video']}: {problem}")
            return {}
        if None in (fps, duration, width, height):
            return {}
        self.media.add(self._rel(path))
        return {
            "format": MEDIA_FORMAT,
            "kind": "video",
            "file": self._rel(path),
            "fps": fps,
            "width": int(width),
            "height": int(height),
            "dt": 1.0 / fps,
            "steps": max(1, round(duration * fps)),
        }

    def _image_files(self, value: object, where: str) -> list[Path]:
        if isinstance(value, str):
            folder = self._file(value, where, "images")
            if folder is None:
                return []
            if not folder.is_dir():
                self.errors.append(f"{where}: images: {value}: no such folder")
                return []
            files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                self.errors.append(f"{where}: images: {value}: no .png or .jpg files in it")
            return files
        if not isinstance(value, list) or not value:
            self.errors.append(f"{where}: images: needs a folder or a list of image files")
            return []
        files = [self._file(v, where, f"images[{i}]") for i, v in enumerate(value)]
        return [f for f in files if f is not None] if all(files) else []

    def _images(self, node: dict, where: str, q: int, n: int) -> dict:
        before = len(self.errors)
        files = self._image_files(node["images"], where)
        fps = self._setting(node, "fps", where)
        sizes = set()
        for f in files:
            problem = check_media(f, IMAGE_SUFFIXES)
            if problem:
                self.errors.append(f"{where}: images: {self._rel(f)}: {problem}")
                continue
            try:
                sizes.add(image_size(f))
            except ValueError as exc:
                self.errors.append(f"{where}: images: {self._rel(f)}: {exc}")
        if len(sizes) > 1:
            self.errors.append(f"{where}: images: frames of different sizes {sorted(sizes)}")
        if len(self.errors) > before or not files or fps is None:
            return {}
        rel = [self._rel(f) for f in files]
        self.media.update(rel)
        ((width, height),) = sizes
        return {
            "format": MEDIA_FORMAT,
            "kind": "images",
            "files": rel,
            "fps": fps,
            "width": width,
            "height": height,
            "dt": 1.0 / fps,
            "steps": len(rel),
        }


def read_spec(path: str | Path) -> Spec:
    """Read and check a spec file (module docstring); SpecError lists every problem."""
    path = Path(path)
    data = load_file(path)
    errors: list[str] = []
    header = _header(data, path.name, errors)
    queries = data.get("queries")
    if not isinstance(queries, list) or not queries:
        errors.append(f"{path.name}: queries: needs a non-empty list")
        queries = []
    s, d = header["subqueries"], len(header["features"])
    reader = _Reader(path, data, header)
    raw, sources = [], []
    for q, query in enumerate(queries):
        nodes = query.get("nodes") if isinstance(query, dict) else query
        if not isinstance(nodes, list):
            errors.append(f"{path.name}: query {q}: nodes: needs a list of nodes in heap order")
            continue
        if s is not None and len(nodes) != n_nodes(s):
            errors.append(
                f"{path.name}: query {q}: nodes: has {len(nodes)} nodes, "
                f"{s} subqueries need 2^{s + 1} - 1 = {n_nodes(s)}"
            )
            continue
        row = [reader.node(q, n, node, d) for n, node in enumerate(nodes)]
        raw.append([f for f, _ in row])
        sources.append([c for _, c in row])
    errors.extend(reader.errors)
    if errors:
        raise SpecError(errors)
    return Spec(
        folder=reader.folder,
        title=header["title"].strip(),
        description=header["description"],
        subqueries=s,
        feature_names=tuple(f["name"] for f in header["features"]),
        feature_info=header["features"],
        scaling=header["scaling"],
        text=dict(header["text"]),
        raw_features=np.array(raw, dtype=float),
        sources=sources,
        media=sorted(reader.media),
    )
