"""Does this checkout's query selection choose what an old checkout's chose? (issue 31; not a test)

Simulates runs (the random world and, when present, the driving database
data/queries-s2-n10000-seed0.npz; k = 1, 2, 3 with the uniform G, s = 2, d = 5; noisy users;
SMC M = 1000; every query chosen by this checkout's screened information gain) and takes the
posterior after 5, 15, 30, 45 and 60 answers of each. On every posterior it selects with
information gain and with volume removal, screened (128 draws, 256 candidates) and not, in this
process (this checkout) and in a child process running the old checkout (``--old``) with the
same generator seed, so the screening draws are the same; it reports how many chosen indices
agree. Where two differ, it scores both queries by the exact float64 path on the whole
posterior and reports whether they tie to float32 resolution (|Δ| ≤ 2⁻²³·|score|). It also
reports the largest relative difference of a chosen query's fused score from its exact one.

``--bench ROUNDS`` instead times the information-gain selection, screened (ROUNDS rounds) and
full (ROUNDS / 4), thread CPU, medians, on a 50-answer posterior of the driving database (k = 2),
old and new interleaved in the same run.

    PYTHONPATH=$PWD .venv/bin/python scripts/check_selection_equality.py --old /work/wt-base
    PYTHONPATH=$PWD .venv/bin/python scripts/check_selection_equality.py --bench 40
"""

from __future__ import annotations

import argparse
import os
import pickle
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DRIVING = "data/queries-s2-n10000-seed0.npz"
RANDOM_N = 2000  # queries of the random world
ANSWERS = (5, 15, 30, 45, 60)
SELECTIONS = [(m, s) for m in ("information", "volume") for s in (True, False)]


def world(name: str, k: int, seed: int, root: Path):  # noqa: ANN201
    """(spec, features) of a world, built alike by either checkout."""
    from app.core.experiment import random_feature_database
    from app.core.model import ModelSpec

    spec = ModelSpec.create(k, 5, 2)
    if name == "driving":
        from app.driving.querydb import QueryDatabase

        return spec, QueryDatabase.load(root / DRIVING).features
    return spec, random_feature_database(RANDOM_N, spec, np.random.default_rng(10_000 + seed))


class Selectors:
    """QuerySelectors per (world, k, seed, method), built on first use."""

    def __init__(self, root: Path) -> None:
        self.root, self.cache = root, {}

    def select(self, key: tuple, method: str, screened: bool, theta, weights, exclude, seed):  # noqa: ANN001, ANN201
        from app.core.acquisition import QuerySelector, Screening

        if (key, method) not in self.cache:
            spec, feats = world(*key, self.root)
            self.cache[(key, method)] = QuerySelector(feats, spec, method, screen=Screening())
        sel = self.cache[(key, method)]
        screen = "default" if screened else None
        c0 = time.thread_time()
        out = sel.select(
            theta, weights, exclude=exclude, rng=np.random.default_rng(seed), screen=screen
        )
        return out.index, out.score, time.thread_time() - c0


def serve() -> None:
    """The old checkout's side: pickled requests on stdin, pickled answers on stdout."""
    selectors = Selectors(Path.cwd())
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    while True:
        try:
            request = pickle.load(inp)
        except EOFError:
            return
        pickle.dump(selectors.select(*request), out)
        out.flush()


class Old:
    """The old checkout's selections, in a child process started in ``root``."""

    def __init__(self, root: Path) -> None:
        env = {**os.environ, "PYTHONPATH": str(root)}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--serve"]
        self.proc = subprocess.Popen(cmd, cwd=root, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE)  # fmt: skip

    def select(self, *request):  # noqa: ANN002, ANN201
        pickle.dump(request, self.proc.stdin)
        self.proc.stdin.flush()
        return pickle.load(self.proc.stdout)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def posteriors(worlds: list[str], seeds: int):  # noqa: ANN201
    """(key, theta, weights, asked) after each of ANSWERS answers of every simulated run."""
    from app.core.acquisition import QuerySelector, Screening
    from app.core.likelihood import AnswerData
    from app.core.priors import BoundedUniformPrior
    from app.core.samplers import SequentialMonteCarlo
    from app.core.users import SimulatedUser, draw_ground_truth

    for name in worlds:
        for k in (1, 2, 3):
            for seed in range(seeds):
                key = (name, k, seed)
                spec, feats = world(*key, ROOT)
                rng = np.random.default_rng(1000 * k + seed)
                user = SimulatedUser(draw_ground_truth(spec, rng), spec, "noisy", rng)
                sel = QuerySelector(feats, spec, "information", screen=Screening())
                smc = SequentialMonteCarlo(BoundedUniformPrior(spec), n_particles=1000, rng=rng)
                data, asked = AnswerData(spec), []
                post = smc.update(data)
                for n in range(1, max(ANSWERS) + 1):
                    q = sel.select(post.samples, post.weights, exclude=asked, rng=rng).index
                    asked.append(q)
                    data.append(feats[q], user.answer(feats[q]))
                    post = smc.update(data)
                    if n in ANSWERS:
                        yield key, post.samples.copy(), post.weights.copy(), list(asked)


def check(old: Old, worlds: list[str], seeds: int) -> int:
    from app.core.acquisition import exact_scores

    new = Selectors(ROOT)
    total = agree = 0
    worst: dict[int, float] = {}
    eps = float(np.finfo(np.float32).eps)
    ties, real = [], []
    for i, (key, theta, weights, asked) in enumerate(posteriors(worlds, seeds)):
        spec, feats = world(*key, ROOT)
        for method, screened in SELECTIONS:
            req = (key, method, screened, theta, weights, asked, 7 * i + 1)
            a, a_score, _ = old.select(*req)
            b, b_score, _ = new.select(*req)
            exact = exact_scores(feats[[a, b]], theta, weights, spec, method)
            error = abs(b_score - exact[1]) / max(abs(exact[1]), 1e-12)
            worst[key[1]] = max(worst.get(key[1], 0.0), error)
            total += 1
            if a == b:
                agree += 1
                continue
            gap = abs(exact[0] - exact[1])
            row = (key, method, screened, len(asked), a, b, exact[0], exact[1], gap)
            (ties if gap <= 2 * eps * max(abs(exact[0]), abs(exact[1])) else real).append(row)
        if (i + 1) % 20 == 0:
            print(f"  {i + 1} posteriors, {agree}/{total} selections agree", flush=True)
    print(f"chosen query the same in {agree} of {total} selections ({total // 4} posteriors)")
    errors = ", ".join(f"k = {k} {e:.1e}" for k, e in sorted(worst.items()))
    print(f"largest relative |fused − exact| score of a chosen query (new): {errors}")
    for label, rows in (("ties to float32 resolution", ties), ("NOT ties", real)):
        print(f"{len(rows)} differing selections are {label}")
        for key, method, screened, n, a, b, sa, sb, gap in rows:
            kind = "screened" if screened else "full"
            print(f"  {key} {method} {kind} after {n}: old {a} ({sa:.9g}), new {b} ({sb:.9g}),"
                  f" exact |Δ| {gap:.2e}")  # fmt: skip
    return 0 if not real else 1


def bench(old: Old, rounds: int) -> int:
    """Screened information-gain selection on a 50-answer driving posterior, old vs new."""
    from app.core.likelihood import AnswerData
    from app.core.priors import BoundedUniformPrior
    from app.core.samplers import SequentialMonteCarlo
    from app.core.users import SimulatedUser, draw_ground_truth

    key = ("driving", 2, 0)
    spec, feats = world(*key, ROOT)
    rng = np.random.default_rng(5)
    user = SimulatedUser(draw_ground_truth(spec, rng), spec, "noisy", rng)
    smc = SequentialMonteCarlo(BoundedUniformPrior(spec), n_particles=1000, rng=rng)
    data = AnswerData(spec)
    asked = [int(q) for q in rng.choice(len(feats), 50, replace=False)]
    for q in asked:
        data.append(feats[q], user.answer(feats[q]))
    post = smc.update(data)
    new = Selectors(ROOT)
    for screened, n in ((True, rounds), (False, max(3, rounds // 4))):
        times: dict[str, list[float]] = {"old": [], "new": []}
        for r in range(n + 2):  # two warm-up rounds
            req = (key, "information", screened, post.samples, post.weights, asked, r)
            a, _, t_old = old.select(*req)
            b, _, t_new = new.select(*req)
            if a != b:
                print(f"round {r}: old chose {a}, new {b}")
            if r >= 2:
                times["old"].append(t_old)
                times["new"].append(t_new)
        what = "screened (128 draws x 10 000, 256 rescored on" if screened else "full (10 000 on"
        print(f"{what} M = 1000) information-gain selection, {n} rounds:")
        for name, values in times.items():
            print(f"  {name}: median CPU {1000 * statistics.median(values):6.1f} ms")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--old", type=Path, default=Path("/work/wt-base"), help="the old checkout")
    p.add_argument("--seeds", type=int, default=8, help="runs per world and k")
    p.add_argument("--bench", type=int, default=0, metavar="ROUNDS", help="time instead")
    p.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.serve:
        serve()
        return 0
    sys.path.insert(0, str(ROOT))
    worlds = ["random"] + (["driving"] if (ROOT / DRIVING).exists() else [])
    old = Old(args.old.resolve())
    try:
        return bench(old, args.bench) if args.bench else check(old, worlds, args.seeds)
    finally:
        old.close()


if __name__ == "__main__":
    sys.exit(main())
