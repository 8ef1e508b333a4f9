"""``rdyn import-queries SPEC --out DB.npz``: a query database from a lab's own files."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the modules are imported when the command runs: `rdyn` starts fast
    from app.imported.database import ImportedDatabase
    from app.imported.spec import Spec

EXIT_INVALID = 2


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The command's arguments."""
    p.add_argument("spec", help="the spec file (.yaml, .yml, .json or .toml; docs/worlds.md)")
    p.add_argument("--out", required=True, help="the query database file to write (.npz)")
    p.add_argument(
        "--absolute-media",
        action="store_true",
        help="record the media folder as an absolute path (default: relative to --out's "
        "folder, so the database and its media can move together)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    """Register ``import-queries`` on the ``rdyn`` subparsers."""
    p = sub.add_parser(
        "import-queries",
        help="build a query database from a spec of your own clips (trajectories or media)",
        description="Read a spec (the world's title, features and, per query and node, its "
        "features and a trajectory file or a media clip), check every file, and write a query "
        "database of the 'imported' world. Every problem is listed; nothing is written then.",
    )
    add_arguments(p)
    p.set_defaults(func=run)


def import_queries(argv: Sequence[str]) -> int:
    """Run ``rdyn import-queries`` with ``argv`` (without the command name); the exit code."""
    p = argparse.ArgumentParser(prog="rdyn import-queries")
    add_arguments(p)
    return run(p.parse_args(list(argv)))


def build_database(spec: Spec, out: Path, *, absolute_media: bool = False) -> ImportedDatabase:
    """The database of a checked spec, its media folder recorded for a file at ``out``."""
    from app.imported.database import FILE_VERSION, WORLD_NAME, ImportedDatabase, scaling
    from app.imported.media_files import sha256

    folder = spec.folder
    media = [[rel, sha256(folder / rel), (folder / rel).stat().st_size] for rel in spec.media]
    mean, std = scaling(spec.raw_features, spec.scaling, spec.feature_info)
    root = str(folder) if absolute_media else os.path.relpath(folder, out.resolve().parent)
    meta = {
        "format": "rdyn-querydb",
        "world": WORLD_NAME,
        "version": FILE_VERSION,
        "title": spec.title,
        "description": spec.description,
        "subqueries": spec.subqueries,
        "feature_names": list(spec.feature_names),
        "features": spec.feature_info,
        "scaling": spec.scaling,
        "text": spec.text,
        "media_root": Path(root).as_posix(),
    }
    return ImportedDatabase(spec.raw_features, mean, std, spec.sources, media, meta)


def run(args: argparse.Namespace) -> int:
    """Import, or list every problem on stderr and exit 2 without writing anything."""
    from app.imported.spec import SpecError, read_spec

    out = Path(args.out)
    problems = []
    if out.suffix.lower() != ".npz":
        problems.append(f"--out {out}: needs a .npz file name")
    if not out.parent.resolve().is_dir():
        problems.append(f"--out {out}: no such folder {out.parent}")
    try:
        spec = read_spec(args.spec)
    except SpecError as exc:
        problems.extend(exc.errors)
        spec = None
    if problems:
        print(f"rdyn import-queries: {len(problems)} problem(s), nothing written:", file=sys.stderr)
        for line in problems:
            print(f"  {line}", file=sys.stderr)
        return EXIT_INVALID
    db = build_database(spec, out, absolute_media=args.absolute_media)
    db.save(out)
    kinds = sorted({c["format"] for query in db.sources for c in query})
    print(
        f"wrote {out}: {len(db)} queries x {db.n_nodes} clips, {len(db.feature_names)} "
        f"features, {len(db.media)} media files ({', '.join(kinds)}); checksum {db.checksum}"
    )
    return 0
