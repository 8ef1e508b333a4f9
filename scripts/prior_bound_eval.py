"""The prior-bound comparison of docs/core.md ("Prior bound"): learn the same truths with
several norm bounds B and print mean r at two checkpoints (not a test; about 150 s per bound
for 6 truths x 40 queries on one core).

Random features (k = 2, s = 2, d = 5, 10 000 queries drawn as `rdyn simulate --world random`
draws them for the seed), SMC with M = 1000, information gain scored on everything, truths
and per-truth seeds as `rdyn simulate --seed S` draws them, so a row equals the run
`rdyn simulate ... --seed S --prior-bound B --screen 0 --no-evidence --no-mode-jumps` up to the
checkpoints printed.

    .venv/bin/python scripts/prior_bound_eval.py --bounds 1 2 3 5 --seed 21 --truths 6 --queries 40
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.core.experiment import (  # noqa: E402
    ExperimentConfig,
    ground_truths,
    random_feature_database,
    run_truth,
    truth_seed,
    truths_seed,
)
from app.core.model import ModelSpec  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bounds", type=float, nargs="+", default=[1.0, 5.0])
    p.add_argument("--seed", type=int, default=21)
    p.add_argument("--truths", type=int, default=6)
    p.add_argument("--queries", type=int, default=40)
    p.add_argument("--early", type=int, default=20, help="the earlier checkpoint")
    p.add_argument("--user", choices=("oracle", "noisy"), default="oracle")
    p.add_argument("--acquisition", default="information")
    args = p.parse_args()
    spec = ModelSpec.create(2, 5, 2)
    features = random_feature_database(10_000, spec, np.random.default_rng([args.seed, 7]))
    truths = ground_truths(spec, args.truths, np.random.default_rng(truths_seed(args.seed)))
    children = [truth_seed(args.seed, i) for i in range(args.truths)]
    print(f"seed {args.seed}, {args.truths} truths, {args.user} users, {args.acquisition}")
    print("| B | r(w1) / r(w2) / r(α1) at early | at end | ± SE at end | worst truth | s |")
    for bound in args.bounds:
        config = ExperimentConfig(
            acquisition=args.acquisition,
            user=args.user,
            queries=args.queries,
            samples=1000,
            threads=1,
            seed=args.seed,
            prior_bound=bound,
        )
        t0, early, final = time.perf_counter(), [], []
        for i, (truth, child) in enumerate(zip(truths, children, strict=True)):
            rows = run_truth(
                features, truth, spec, config, np.random.default_rng(child), truth_index=i
            )
            for out, row in ((early, rows[min(args.early, args.queries)]), (final, rows[-1])):
                out.append([row["r_w1"], row["r_w2"], row["r_alpha1"]])
        e, f = np.array(early), np.array(final)
        se = f.std(axis=0, ddof=1) / np.sqrt(len(f)) if len(f) > 1 else np.zeros(3)
        fmt = lambda v: " / ".join(f"{x:.2f}" for x in v)  # noqa: E731
        print(
            f"| {bound:g} | {fmt(e.mean(0))} | {fmt(f.mean(0))} | {fmt(se)} | {fmt(f.min(0))} "
            f"| {time.perf_counter() - t0:.0f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
