"""A query database file of any world: its checksum, its atomic write and its checked read.

A file is an .npz of named arrays plus ``metadata`` (JSON: ``format`` "rdyn-querydb", the
``world`` — absent for driving —, ``version`` and the world's own keys) and ``checksum`` (a
SHA-256 over the metadata and every array, :func:`content_checksum`). Every world's database
class saves and loads through :func:`write_database` and :func:`read_database`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from app.worlds.base import world_of

FILE_FORMAT = "rdyn-querydb"


def content_checksum(arrays: dict[str, np.ndarray], metadata: dict) -> str:
    """Hex SHA-256 over the metadata JSON and each array's name, dtype, shape and bytes."""
    digest = hashlib.sha256(json.dumps(metadata, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def write_database(
    path: str | os.PathLike, arrays: dict[str, np.ndarray], metadata: dict, checksum: str
) -> None:
    """Write the file atomically (compressed, a temporary file beside ``path``, then renamed):
    a crash or a full disk leaves the old file or none, never half of one."""
    path = Path(path)
    meta = json.dumps(metadata, sort_keys=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez_compressed(fh, **arrays, metadata=np.array(meta), checksum=np.array(checksum))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_database(
    path: str | os.PathLike,
    *,
    world: str,
    version: int,
    names: Sequence[str],
    error: type[Exception],
    rebuild: str,
) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays ``names`` and the metadata of a file of ``world`` at ``version``, its checksum
    verified; ``error`` naming the file otherwise (not a database, another world, another
    version — saying ``rebuild`` —, unreadable, checksum mismatch). A missing file raises
    ``FileNotFoundError``. The format, world and version are checked before the arrays are
    read, so a file of another kind is refused with a message that says so."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(str(npz["metadata"]))
            if not isinstance(meta, dict) or meta.get("format") != FILE_FORMAT:
                raise error(f"{path}: not a query database file ({FILE_FORMAT})")
            if world_of(meta) != world:
                found = world_of(meta)
                raise error(f"{path}: a database of the {found!r} world, not of the {world!r} one")
            if meta.get("version") != version:
                raise error(
                    f"{path}: {world} query database file version {meta.get('version')}, this "
                    f"code reads version {version} only; {rebuild}"
                )
            arrays = {name: npz[name] for name in names}
            stored = str(npz["checksum"])
    except (FileNotFoundError, error):
        raise
    except Exception as exc:  # zip, zlib, KeyError, JSON or format errors all mean "unreadable"
        raise error(f"{path}: unreadable query database ({exc})") from exc
    if content_checksum(arrays, meta) != stored:
        raise error(f"{path}: checksum mismatch, the file is corrupted or was modified")
    return arrays, meta
