"""Benchmark of the learning core at the paper's scale (`make bench`).

Measures, on random-feature queries (k=2, s=2, d=5, features uniform in [-1, 1]):
1. the full per-answer update: SMC (M=1000) absorbing one more answer after 50, then
   information-gain selection over N=10 000 queries with M=1000 on 2 worker processes —
   median over 20 answers;
2. the same update when the SMC rejuvenates (resample + move), which is the slow case;
3. selection alone (fused float32 kernel, in 1 and in 2 processes) at N ∈ {10 000, 100 000},
   M=1000, for volume removal and information gain, the screened (two-stage) information-gain
   selection of the study server, and the exact float64 path at N=10 000;
4. the paper's MH (50 chains, 340 steps) after 50 answers;
5. the model grid (issue 16): screened and full information-gain selection, one process,
   N=10 000, M=1000 (prior samples, unequal weights), for k=2 with the uniform G, k=2 with
   G=[[0.8, 0.2], [0.2, 0.8]], k=3 uniform and k=3 band, in interleaved rounds so every model
   sees the same load; beside them the exact float64 path (what these models ran on before
   the general fused kernel), and each model's time over the k=2 uniform one (targets: ≤ 2×
   for k=2, ≤ 4× for k=3).
6. the reported naming of a posterior (issue 29: every per-mode figure the server shows or
   exports aligns the samples of a snapshot, ``app.core.naming.reported_naming``) beside the
   plain weighted mean it replaced, M=1000: the 50-answer posterior (k=2) and a k=3 prior
   sample (``--naming-only`` runs only this part, on prior samples).
Timings are medians of repeated runs in this process; the machine is noisy, so compare within
one run. Results are printed as a table and written to results/bench.json.
``--grid-only`` runs only part 5; ``--no-exact`` leaves out its float64 rows (about 10 s each).
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from pathlib import Path

import numpy as np

from app.core.acquisition import QuerySelector, Screening, exact_scores
from app.core.experiment import random_feature_database
from app.core.likelihood import AnswerData
from app.core.model import ModelSpec, transition_prior
from app.core.naming import reported_naming
from app.core.priors import BoundedUniformPrior
from app.core.samplers import MetropolisHastings, SequentialMonteCarlo
from app.core.users import SimulatedUser, draw_ground_truth


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def ms(values: list[float]) -> str:
    return f"{1000 * statistics.median(values):8.1f} ms (median of {len(values)})"


GRID = (
    ("k2_uniform", 2, "uniform"),
    ("k2_G0.8", 2, [[0.8, 0.2], [0.2, 0.8]]),
    ("k3_uniform", 3, "uniform"),
    ("k3_band", 3, "band"),
)


def model_grid(rng: np.random.Generator, exact: bool, rounds: int = 15) -> dict:
    """Selection times for the models of GRID (part 5 of the module docstring)."""
    cases = []
    for name, k, G in GRID:
        spec = ModelSpec.create(k, 5, 2, transition_prior(G, k))
        feats = random_feature_database(10_000, spec, rng)
        theta = BoundedUniformPrior(spec).sample(rng, 1000)
        weights = rng.dirichlet(np.full(1000, 5.0))
        screened = QuerySelector(feats, spec, "information", screen=Screening(128, 256))
        cases.append((name, screened, theta, weights))
    results: dict[str, list[float]] = {}

    def once(key: str, fn) -> None:  # noqa: ANN001
        t0 = time.perf_counter()
        fn()
        results.setdefault(key, []).append(time.perf_counter() - t0)

    for r in range(rounds):
        for name, sel, theta, weights in cases:
            pick = lambda s=sel, t=theta, w=weights: s.select(t, w, rng=rng)  # noqa: E731
            once(f"grid_screened_{name}", pick)
            if r % 3 == 0:  # full (unscreened) selection: every query on every sample
                full = lambda s=sel, t=theta, w=weights: s.select(t, w, rng=rng, screen=None)  # noqa: E731
                once(f"grid_full_{name}", full)
            if exact and r < 2 and name != "k2_uniform":
                slow = lambda s=sel, t=theta, w=weights: s.select(t, w, rng=rng, exact=True)  # noqa: E731
                once(f"grid_screened_{name}_exact_float64", slow)
    return results


def grid_ratios(results: dict[str, list[float]]) -> list[str]:
    """Each model's median over the k=2 uniform one, with the issue-16 targets."""
    lines = []
    for kind in ("screened", "full"):
        base = statistics.median(results[f"grid_{kind}_k2_uniform"])
        for name, k, _ in GRID[1:]:
            ratio = statistics.median(results[f"grid_{kind}_{name}"]) / base
            target = 2.0 if k == 2 else 4.0
            met = "met" if ratio <= target else "NOT met"
            lines.append(
                f"  {kind} {name} / k2_uniform: {ratio:4.2f}x (target <= {target:.0f}x: {met})"
            )
    return lines


def naming_costs(theta: np.ndarray, weights: np.ndarray, rng: np.random.Generator) -> dict:
    """Part 6: reported_naming of (theta, weights) (k = 2) and of a k = 3 prior sample, beside
    the plain weighted mean, float32 samples as a snapshot stores them."""
    spec3 = ModelSpec.create(3, 5, 2)
    theta3 = BoundedUniformPrior(spec3).sample(rng, 1000)
    out = {}
    for k, spec, th in ((2, ModelSpec.create(2, 5, 2), theta), (3, spec3, theta3)):
        th = th.astype(np.float32).astype(float)
        w = weights if k == 2 else np.full(len(th), 1.0 / len(th))
        out[f"naming_reported_k{k}"] = timed(lambda s=spec, t=th, w=w: reported_naming(t, w, s), 30)
        out[f"naming_plain_mean_k{k}"] = timed(lambda t=th, w=w: w @ t, 30)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid-only", action="store_true", help="run only the model grid")
    parser.add_argument("--no-exact", action="store_true", help="no float64 rows in the grid")
    parser.add_argument("--naming-only", action="store_true", help="run only the naming part")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    if args.naming_only:
        theta = BoundedUniformPrior(ModelSpec.create(2, 5, 2)).sample(rng, 1000)
        report(naming_costs(theta, np.full(1000, 1e-3), rng), Path("results/bench-naming.json"))
        return
    if args.grid_only:
        report(model_grid(rng, exact=not args.no_exact), Path("results/bench-grid.json"))
        return
    spec = ModelSpec.create(2, 5, 2)
    prior = BoundedUniformPrior(spec)
    feats = random_feature_database(10_000, spec, rng)
    user = SimulatedUser(draw_ground_truth(spec, rng), spec, "oracle", rng)
    selector = QuerySelector(feats, spec, "information", workers=2)
    data = AnswerData(spec)
    smc = SequentialMonteCarlo(prior, n_particles=1000, rng=rng)
    post = smc.update(data)
    asked: list[int] = []
    for _ in range(50):  # reach the paper's scale: 50 answered, actively chosen queries
        q = selector.select(post.samples, post.weights, exclude=asked, rng=rng).index
        asked.append(q)
        data.append(feats[q], user.answer(feats[q]))
        post = smc.update(data)
    results: dict[str, list[float]] = {}

    def full_update(state: SequentialMonteCarlo, d: AnswerData, q: int) -> None:
        d.append(feats[q], user.answer(feats[q]))
        p = state.update(d)
        selector.select(p.samples, p.weights, exclude=asked, rng=rng)

    candidates = [i for i in rng.permutation(10_000) if i not in asked][:20]
    results["full_update"] = []
    results["full_update_rejuvenating"] = []
    for q in candidates:
        state, d = copy.deepcopy(smc), copy.deepcopy(data)
        t0 = time.perf_counter()
        full_update(state, d, q)
        results["full_update"].append(time.perf_counter() - t0)
        forced, d = copy.deepcopy(smc), copy.deepcopy(data)
        t0 = time.perf_counter()
        d.append(feats[q], user.answer(feats[q]))
        forced.update(d)
        p = forced.rejuvenate(d)  # the slow case: resample and move every population
        selector.select(p.samples, p.weights, exclude=asked, rng=rng)
        results["full_update_rejuvenating"].append(time.perf_counter() - t0)

    selector.close()
    theta, weights = post.samples, post.weights
    for n in (10_000, 100_000):
        big = feats if n == 10_000 else random_feature_database(n, spec, rng)
        for method in ("volume", "information"):
            for workers in (1, 2):
                sel = QuerySelector(big, spec, method, workers=workers)
                reps = 15 if n == 10_000 else 5
                key = f"select_{method}_N{n}_{workers}proc"
                results[key] = timed(lambda s=sel: s.scores(theta, weights), reps)
                sel.close()
    for workers in (1, 2):  # the study server's default: screen on 128 draws, rescore 256
        sel = QuerySelector(feats, spec, "information", workers=workers, screen=Screening())
        key = f"select_information_N10000_screened_{workers}proc"
        results[key] = timed(lambda s=sel: s.select(theta, weights, rng=rng), 15)
        sel.close()
    results["select_information_N10000_exact_float64"] = timed(
        lambda: exact_scores(feats, theta, weights, spec, "information"), 2
    )
    mh = MetropolisHastings(prior, n_samples=1000, rng=rng)
    results["mh_update_50_answers"] = timed(lambda: mh.update(data), 5)
    results.update(model_grid(rng, exact=not args.no_exact))
    results.update(naming_costs(theta, weights, rng))
    report(results, Path("results/bench.json"))


def report(results: dict[str, list[float]], out: Path) -> None:
    """Print the table (and the grid's ratios, if it ran) and write the medians to ``out``."""
    print("Learning-core benchmark (k=2, s=2, d=5, M=1000 unless named)")
    for name, values in results.items():
        print(f"  {name:52s} {ms(values)}")
    if "grid_screened_k2_uniform" in results:
        print("\n".join(grid_ratios(results)))
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = {
        k: {"median_ms": 1e3 * statistics.median(v), "n": len(v)} for k, v in results.items()
    }
    out.write_text(json.dumps(summary, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
