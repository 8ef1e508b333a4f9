"""The world of a simulation run: its query database and model spec, from the options of
``rdyn simulate`` (:mod:`app.experiments.cli`) or those ``rdyn diagnose`` rebuilds from a run's
config.json (:mod:`app.experiments.diagnose`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from app.core.experiment import random_feature_database
from app.core.model import Array, ModelSpec, transition_prior

# `rdyn simulate`'s posterior samples M by world: the driving world's is a new study's
# (StudyConfig.samples; M = 2000 learns α by +0.11 ± 0.05 over 1000 for noisy users on 60
# truths, docs/experiments/session.md); in random features 2000 does not help.
DEFAULT_SAMPLES = {"driving": 2000, "random": 1000, "navigation": 2000}
# `rdyn simulate --world W` without --database: the world's default database (not built here:
# the command that builds it is in the error)
DEFAULT_DATABASES = {
    "driving": Path("data/queries-s2-n10000-seed0.npz"),
    "navigation": Path("data/navigation-s2-n10000-seed0.npz"),
}
BUILD_COMMANDS = {
    "driving": "rdyn build-queries --n 10000 --subqueries 2 --seed 0",
    "navigation": "rdyn build-queries --world navigation --n 10000 --subqueries 2 --seed 0",
}


def load_world(args: argparse.Namespace) -> tuple[Array, ModelSpec, dict]:
    """The query database (N, 2**(s+1) − 1, d), the model spec and a description of the
    database of a run: ``rdyn simulate``'s options, or those ``rdyn diagnose`` reads back from
    the run's config.json."""
    bias = bool(getattr(args, "mode_bias", False))
    if args.world == "random":
        G = transition_prior(_parse_g(args.transition_prior), args.modes)
        spec = ModelSpec.create(args.modes, args.features, args.subqueries, G, mode_bias=bias)
        rng = np.random.default_rng([args.seed, 7])
        feats = random_feature_database(args.database_size, spec, rng)
        return feats, spec, {"database": f"random-uniform[-1,1] n={args.database_size}"}
    if args.database is None and args.world in DEFAULT_DATABASES:
        args.database = DEFAULT_DATABASES[args.world]
    if args.database is None or not args.database.exists():
        build = BUILD_COMMANDS.get(args.world, f"rdyn build-queries --world {args.world}")
        raise SystemExit(
            f"--world {args.world}: no query database at {args.database} (--database PATH); "
            f"build the default one with `{build}`"
        )
    from app.worlds.registry import load_query_database  # a database is only needed here

    try:
        db = load_query_database(args.database)
    except ValueError as exc:
        raise SystemExit(f"--database: {exc}") from exc
    if db.world != args.world:
        raise SystemExit(f"--world {args.world}: {args.database} is a {db.world} database")
    G = transition_prior(_parse_g(args.transition_prior), args.modes)
    spec = ModelSpec.create(args.modes, db.features.shape[2], db.subqueries, G, mode_bias=bias)
    return db.features, spec, {"database": f"{args.database} sha256={db.checksum[:12]}"}


def _parse_g(text: str) -> str | Array:
    if text in ("uniform", "identity", "band"):
        return text
    try:
        return np.asarray(json.loads(text), dtype=float)
    except (json.JSONDecodeError, ValueError) as exc:
        raise SystemExit(f"--transition-prior: not a name or a JSON matrix: {text}") from exc
