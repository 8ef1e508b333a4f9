"""Imported query databases: the file ``rdyn import-queries`` writes and the world loads.

An .npz with ``raw_features`` (N, nodes, d), the scaling ``feature_mean``/``feature_std`` (d,),
``clips`` (JSON: per query, per node, the clip without its features, media paths relative to
the media folder), ``media`` (JSON: [relative path, SHA-256, bytes] of every media file),
``metadata`` (JSON: {"format": "rdyn-querydb", "world": "imported", "version", "title",
"description", "subqueries", "feature_names", "features", "scaling", "text", "media_root"})
and ``checksum``, a SHA-256 over all of it (``app.worlds.dbfile.content_checksum``), so the
media bytes are covered through their hashes. ``media_root`` is the folder the media come
from: relative to the database file's folder, or absolute.

Media clips (``rdyn-media/1``) get URLs ``/media/{checksum}/{path}`` (``app.web.media``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np

from app.driving.features import feature_scaling, scale_features
from app.driving.tree import n_nodes, node_label, path_to
from app.worlds.base import MEDIA_FORMAT
from app.worlds.dbfile import content_checksum, read_database, write_database

WORLD_NAME = "imported"
FILE_VERSION = 1
MEDIA_URL = "/media"
_ARRAYS = ("raw_features", "feature_mean", "feature_std", "clips", "media")


class ImportedDatabaseError(ValueError):
    """An imported database file cannot be read or fails its checksum."""


@dataclass(frozen=True, eq=False)
class ImportedDatabase:
    """A query database of an imported world (module docstring); a ``QueryDb``.

    ``sources``: per query, per node, the clip without features (media paths relative to
    the media folder); ``media``: [path, sha256, bytes] rows; ``path``: the file it was
    read from (None before it is saved)."""

    raw_features: np.ndarray
    feature_mean: np.ndarray
    feature_std: np.ndarray
    sources: list[list[dict]]
    media: list[list]
    meta: dict
    path: Path | None = None
    features: np.ndarray = field(init=False, repr=False)
    checksum: str = field(init=False)
    world: str = field(init=False, default=WORLD_NAME)

    def __post_init__(self) -> None:
        scaled = scale_features(self.raw_features, self.feature_mean, self.feature_std)
        object.__setattr__(self, "features", scaled)
        object.__setattr__(self, "checksum", content_checksum(self._arrays(), self.meta))

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(self.meta["feature_names"])

    @property
    def subqueries(self) -> int:
        return int(self.meta["subqueries"])

    @property
    def title(self) -> str:
        return str(self.meta["title"])

    @property
    def text(self) -> dict[str, str]:
        """The participant page's words the spec gave (agent, task, instructions)."""
        return dict(self.meta.get("text", {}))

    def __len__(self) -> int:
        return int(self.raw_features.shape[0])

    @property
    def n_nodes(self) -> int:
        """Clips per query, 2^(s+1) − 1."""
        return n_nodes(self.subqueries)

    @property
    def media_folder(self) -> Path | None:
        """The folder the media files are served from (None: not saved or loaded yet)."""
        root = Path(self.meta["media_root"])
        if root.is_absolute():
            return root
        return None if self.path is None else (self.path.parent / root).resolve()

    def media_files(self) -> dict[str, str]:
        """Relative media path → its SHA-256."""
        return {str(p): str(h) for p, h, _ in self.media}

    def _arrays(self) -> dict[str, np.ndarray]:
        return {
            "raw_features": self.raw_features,
            "feature_mean": self.feature_mean,
            "feature_std": self.feature_std,
            "clips": np.array(json.dumps(self.sources, sort_keys=True)),
            "media": np.array(json.dumps(self.media)),
        }

    def clip(self, query_index: int, node: int) -> dict:
        """The JSON-able clip of one node of one query (``rdyn-topdown/1`` or ``rdyn-media/1``)."""
        q = self._check(query_index, node)
        clip = json.loads(json.dumps(self.sources[q][node]))  # a copy
        if clip["format"] == MEDIA_FORMAT:
            if "file" in clip:
                clip["src"] = self.media_url(clip.pop("file"))
            if "files" in clip:
                clip["frames"] = [self.media_url(f) for f in clip.pop("files")]
        clip["t0"] = self._start(q, node)
        clip["features"] = {
            "names": list(self.feature_names),
            "raw": [float(x) for x in self.raw_features[q, node]],
            "scaled": [float(x) for x in self.features[q, node]],
        }
        clip.update(query=q, node=int(node), label=node_label(int(node)))
        return clip

    def query_clips(self, query_index: int) -> list[dict]:
        """The clips of all nodes of one query, in heap order."""
        return [self.clip(query_index, n) for n in range(self.n_nodes)]

    def duration(self, query_index: int, node: int) -> float:
        """Seconds one node's clip lasts (steps · dt)."""
        source = self.sources[query_index][node]
        return float(source["steps"]) * float(source["dt"])

    def media_url(self, rel: str) -> str:
        """The URL a media file of this database is served at."""
        return f"{MEDIA_URL}/{self.checksum}/{quote(rel)}"

    def _start(self, q: int, node: int) -> float:
        """t0: the durations of the clips before this one on its path from q0."""
        return round(sum(self.duration(q, n) for n in path_to(node)[:-1]), 9)

    def _check(self, query_index: int, node: int) -> int:
        if not 0 <= int(query_index) < len(self):
            raise IndexError(f"query index {query_index} out of range [0, {len(self)})")
        if not 0 <= int(node) < self.n_nodes:
            raise IndexError(f"node {node} out of range [0, {self.n_nodes})")
        return int(query_index)

    def save(self, path: str | os.PathLike) -> None:
        """Write the database atomically (``app.worlds.dbfile``)."""
        path = Path(path)
        write_database(path, self._arrays(), self.meta, self.checksum)
        object.__setattr__(self, "path", path.resolve())

    @classmethod
    def load(cls, path: str | os.PathLike) -> ImportedDatabase:
        """Read a database written by ``save``; ``ImportedDatabaseError`` naming the problem
        if it is missing, unreadable, of another world or version, or fails its checksum."""
        rebuild = "import it again (rdyn import-queries)"
        try:
            arrays, meta = read_database(path, world=WORLD_NAME, version=FILE_VERSION,
                                         names=_ARRAYS, error=ImportedDatabaseError,
                                         rebuild=rebuild)  # fmt: skip
        except FileNotFoundError as exc:
            raise ImportedDatabaseError(f"{path}: no such file") from exc
        return cls(
            arrays["raw_features"],
            arrays["feature_mean"],
            arrays["feature_std"],
            json.loads(str(arrays["clips"])),
            json.loads(str(arrays["media"])),
            meta,
            Path(path).resolve(),
        )


def scaling(raw: np.ndarray, how: str, info: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of the features: standardised over every node like driving's, none (0, 1)
    or given per feature (``mean`` default 0, ``scale``)."""
    d = raw.shape[-1]
    if how == "standardise":
        return feature_scaling(raw)
    if how == "none":
        return np.zeros(d), np.ones(d)
    return (
        np.array([float(f.get("mean", 0.0)) for f in info]),
        np.array([float(f["scale"]) for f in info]),
    )
