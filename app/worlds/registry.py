"""Which worlds exist, and the one way to open a query database of any of them."""

from __future__ import annotations

import importlib
import json
import os
from typing import cast

import numpy as np

from app.worlds.base import QueryDb, World, world_of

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
    """The world a query database file records (reads only its metadata)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            metadata = json.loads(str(data["metadata"]))
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a query database file ({exc})") from exc
    return world_of(metadata)


def load_query_database(path: str | os.PathLike) -> QueryDb:
    """Open a query database of any world (the world its metadata records)."""
    return get_world(database_world(path)).load(str(path))
