"""Optimised queries on posterior draws or on every sample (not a test).

For the last posteriors of a random-features run of ``rdyn simulate`` (its posterior.npz and
config.json: database size and seed, k = 2, s = 2, d = 5 and uniform G assumed as the run's),
optimises the next query from the 3 best database queries (I on every sample) on 128 draws,
256 draws and all the weighted samples, and prints the optimised query's I(a; θ) on the whole
posterior, its start's, the seconds and L-BFGS-B's evaluations, averaged over every
``--every``-th truth. Prints a Markdown table.

    python scripts/optimise_draws_eval.py RUN_FOLDER [--every 3]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from app.core.acquisition import QuerySelector
from app.core.experiment import random_feature_database
from app.core.model import ModelSpec
from app.core.optimise import QueryOptimisation, optimise_selection


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a folder written by rdyn simulate --world random")
    parser.add_argument("--every", type=int, default=3, help="every n-th truth (default 3)")
    args = parser.parse_args()
    config = json.loads((args.run / "config.json").read_text())
    spec = ModelSpec.create(config["modes"], config["features"], config["subqueries"])
    rng = np.random.default_rng([config["seed"], 7])  # the run's database (worlds.load_world)
    feats = random_feature_database(config["database_size"], spec, rng)
    selector = QuerySelector(feats, spec, "information", threads=1)
    results: dict[str, list[tuple[float, float, float, int]]] = {}
    with np.load(args.run / "posterior.npz") as post:
        samples, weights = post["samples"], post["weights"]
    truths = range(0, samples.shape[0], args.every)
    for t in truths:
        theta, w = samples[t].astype(float), weights[t]
        scores = selector.scores(theta, w)
        for name, particles in (("128 draws", 128), ("256 draws", 256), ("all samples", None)):
            start = time.perf_counter()
            options = QueryOptimisation(3, particles, 50)
            best = optimise_selection(
                feats, scores, theta, w, spec, options, np.random.default_rng(t)
            )
            spent = time.perf_counter() - start
            results.setdefault(name, []).append(
                (best.score, best.start_score, spent, best.evaluations)
            )
    print(f"{args.run}: truths {list(truths)}\n")
    print("| optimised on | I(a; θ), nats (its start) | seconds per query | evaluations |")
    print("|---|---|---|---|")
    for name, rows in results.items():
        score, start, seconds, evaluations = np.mean(rows, axis=0)
        print(f"| {name} | {score:.3f} ({start:.3f}) | {seconds:.2f} | {evaluations:.0f} |")


if __name__ == "__main__":
    main()
