"""How much a screened (two-stage) selection loses against scoring every query (not a test).

Runs simulated oracle users with SMC (M=1000) and full information-gain selection; at every
iteration it also makes screened selections (:class:`app.core.acquisition.Screening`) from the
same posterior and compares them with the full one: how often the same query is chosen, and
the information gain of the screened choice as a fraction of the best (both on the whole
posterior). Times are medians in this process. Prints a Markdown table.

    python scripts/screening_eval.py [--world random|driving] [--truths 3] [--queries 40]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.core.acquisition import QuerySelector, Screening  # noqa: E402
from app.core.experiment import random_feature_database  # noqa: E402
from app.core.likelihood import AnswerData  # noqa: E402
from app.core.model import ModelSpec  # noqa: E402
from app.core.priors import BoundedUniformPrior  # noqa: E402
from app.core.samplers import SequentialMonteCarlo  # noqa: E402
from app.core.users import SimulatedUser, draw_ground_truth  # noqa: E402

SETTINGS = [(64, 256), (128, 256), (128, 512), (256, 256)]
QUERY_DB = ROOT / "data" / "queries-s2-n10000-seed0.npz"


def features_of(world: str, spec: ModelSpec, rng: np.random.Generator) -> np.ndarray:
    if world == "random":
        return random_feature_database(10_000, spec, rng)
    from app.driving.querydb import QueryDatabase

    return QueryDatabase.load(QUERY_DB).features


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", choices=("random", "driving"), default="random")
    p.add_argument("--truths", type=int, default=3)
    p.add_argument("--queries", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    spec = ModelSpec.create(2, 5, 2)
    feats = features_of(args.world, spec, rng)
    full = QuerySelector(feats, spec, "information")
    screened = {
        s: QuerySelector(feats, spec, "information", screen=Screening(*s)) for s in SETTINGS
    }
    agree = {s: [] for s in SETTINGS}
    ratio = {s: [] for s in SETTINGS}
    times = {s: [] for s in SETTINGS}
    times["full"] = []
    for t in range(args.truths):
        user = SimulatedUser(draw_ground_truth(spec, rng), spec, "oracle", rng)
        smc = SequentialMonteCarlo(BoundedUniformPrior(spec), n_particles=1000, rng=rng)
        data = AnswerData(spec)
        post = smc.update(data)
        asked: list[int] = []
        for _ in range(args.queries):
            t0 = time.perf_counter()
            best = full.select(post.samples, post.weights, exclude=asked, rng=rng)
            times["full"].append(time.perf_counter() - t0)
            top = np.nanmax(best.scores)
            for s, sel in screened.items():
                t0 = time.perf_counter()
                choice = sel.select(post.samples, post.weights, exclude=asked, rng=rng)
                times[s].append(time.perf_counter() - t0)
                agree[s].append(choice.index == best.index)
                ratio[s].append(best.scores[choice.index] / top if top > 0 else 1.0)
            asked.append(best.index)
            data.append(feats[best.index], user.answer(feats[best.index]))
            post = smc.update(data)
        print(f"truth {t + 1}/{args.truths} done", file=sys.stderr)
    n = len(times["full"])
    print(f"\n{args.world} world, {args.truths} truths x {args.queries} selections, N=10000 M=1000")
    print("| selection | same query as full | IG/best: median | 5th pct | min | time (1 proc) |")
    print("|---|---|---|---|---|---|")
    full_ms = 1e3 * statistics.median(times["full"])
    print(f"| full | 100% | 1.000 | 1.000 | 1.000 | {full_ms:.0f} ms |")
    for s in SETTINGS:
        r = np.array(ratio[s])
        print(
            f"| screen {s[0]} particles, {s[1]} candidates | {100 * np.mean(agree[s]):.0f}% "
            f"| {np.median(r):.3f} | {np.percentile(r, 5):.3f} | {r.min():.3f} "
            f"| {1e3 * statistics.median(times[s]):.0f} ms |"
        )
    print(f"({n} posteriors)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
