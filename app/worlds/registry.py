"""Which worlds exist, and the one way to open a query database of any of them."""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Sequence
from typing import cast

import numpy as np

from app.worlds.base import DEFAULT_WORLD, QueryDb, World, world_of

BUILT_IN: dict[str, str] = {
    "driving": "app.driving.world",
    "navigation": "app.navigation.world",
    "imported": "app.imported.world",
}
"""World name → the module exposing its ``WORLD``."""


class UnknownWorldError(ValueError):
    """A world name this installation does not have."""


def get_world(name: str) -> World:
    """The world called ``name``; ``UnknownWorldError`` listing the known ones otherwise."""
    module = BUILT_IN.get(name)
    if module is None:
        known = ", ".join(sorted(BUILT_IN))
        raise UnknownWorldError(f"unknown world {name!r}; the worlds are: {known}")
    return cast(World, importlib.import_module(module).WORLD)


def worlds() -> list[World]:
    """Every world, in the order of :data:`BUILT_IN`."""
    return [get_world(name) for name in BUILT_IN]


def database_world(path: str | os.PathLike) -> str:
    """The world a query database file records (reads only its metadata); a missing file
    raises ``FileNotFoundError``, any other unreadable one ``ValueError`` naming it."""
    try:
        with np.load(path, allow_pickle=False) as data:
            metadata = json.loads(str(data["metadata"]))
    except FileNotFoundError:
        raise
    except (OSError, KeyError, ValueError, AttributeError) as exc:
        raise ValueError(f"{path}: not a query database file ({exc})") from exc
    if not isinstance(metadata, dict):
        raise ValueError(f"{path}: not a query database file (its metadata is not an object)")
    return world_of(metadata)


def load_query_database(path: str | os.PathLike) -> QueryDb:
    """Open a query database of any world (the world its metadata records)."""
    name = database_world(path)
    try:
        world = get_world(name)
    except UnknownWorldError as exc:
        raise UnknownWorldError(f"{path}: {exc}") from exc
    return world.load(str(path))


def world_of_database(db: QueryDb) -> World:
    """The world of a loaded query database (``db.world``)."""
    return get_world(getattr(db, "world", DEFAULT_WORLD))


def world_block(db: QueryDb) -> dict:
    """``{"name", "title", "renderer", "text"}`` of a loaded database's world: the world's
    optional ``for_database(db)`` (an imported database: its spec's title and words), else its
    attributes."""
    world = world_of_database(db)
    hook = getattr(world, "for_database", None)
    if hook is not None:
        block = dict(hook(db))
        return {**block, "text": dict(block.get("text") or {})}
    return {
        "name": world.name,
        "title": world.title,
        "renderer": world.renderer,
        "text": dict(world.text),
    }


def warm_up(world: World) -> None:
    """Call the world's optional ``warm_up()`` (driving compiles its kernels there)."""
    hook = getattr(world, "warm_up", None)
    if hook is not None:
        hook()


def practice_query(db: QueryDb, *, skip: Sequence[int] = ()) -> int:
    """The practice query of a study that asks for one to be chosen: the world's optional
    ``practice_query(db, skip=...)`` (driving: a clear choice), else the first query not in
    ``skip`` (0 if every one is)."""
    hook = getattr(world_of_database(db), "practice_query", None)
    if hook is not None:
        return int(hook(db, skip=skip))
    return next((q for q in range(len(db)) if q not in skip), 0)
