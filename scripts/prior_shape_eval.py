"""Which prior shape learns best, and is the naming certainty calibrated? (issue 29)

Runs the learning loop of ``rdyn simulate`` (random features, k = 2, s = 2, d = 5, N = 10 000,
SMC M = 1000 with mode jumps, information gain, screened 128:256, noisy users, 40 queries; the
same database, truths and random streams as ``rdyn simulate --seed S``) with each of several
priors on the same truths, two truths at a time, and prints per prior: r at 40 queries as
reported and up to naming, the mean naming certainty and the share of truths whose reported
naming is the truth's own (a calibrated certainty has the two equal). Priors (all with
‖w_j‖, ‖α_j‖ ≤ 5 and the label order): ``uniform`` (the default, uniform on the balls),
``norm1`` / ``norm2`` (uniform directions, norm density ∝ r^(p−1) with p = 1, 2 instead of
p = d), ``gauss1`` (N(0, 1) entries for w, N(0, 2) for α: the law ``rdyn simulate``'s truths
are drawn from), ``gauss2`` (N(0, 4) entries). ``--truths prior`` draws the truths from the
default prior instead of N(0, 1) entries.

    PYTHONPATH=$PWD python scripts/prior_shape_eval.py --seeds 3101 3102 3103 2901 2902 2903
"""

from __future__ import annotations

import argparse
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.core.acquisition import Screening  # noqa: E402
from app.core.experiment import (  # noqa: E402
    ExperimentConfig,
    ground_truths,
    random_feature_database,
    run_truth,
    truth_seed,
    truths_seed,
)
from app.core.metrics import alignment  # noqa: E402
from app.core.model import Array, ModelSpec, pack  # noqa: E402
from app.core.naming import best_relabelling, reported_naming  # noqa: E402
from app.core.priors import DEFAULT_BOUND, BoundedUniformPrior, in_support  # noqa: E402

SPEC = ModelSpec.create(2, 5, 2)
PRIORS = ("uniform", "norm1", "norm2", "gauss1", "gauss2")


def _label_order(alpha: Array) -> Array:
    alpha[:, :, 0] = np.abs(alpha[:, :, 0])
    order = np.argsort(-alpha[:, :, 0], axis=1)
    return np.take_along_axis(alpha, order[:, :, None], axis=1)


class ShapedPrior:
    """Direction uniform, the norm of every w_j and α_j with density ∝ r^(p − 1) on [0, B]
    (``power`` p; p = d is the uniform ball), or (``scales``) Gaussian entries with sd
    (σ_w, σ_α) truncated to the balls; the label order. Both are symmetric under the mode
    jumps, as the SMC's jump moves assume."""

    def __init__(self, spec: ModelSpec, power: float = 1.0, scales: tuple | None = None) -> None:
        self.spec, self.power, self.scales, self.bound = spec, power, scales, DEFAULT_BOUND

    def _vectors(self, theta: Array) -> Array:
        k, d = self.spec.modes, self.spec.features
        return theta[:, : (2 * k - 1) * d].reshape(-1, 2 * k - 1, d)

    def log_prob(self, theta: Array) -> Array:
        k, d = self.spec.modes, self.spec.features
        v = self._vectors(theta)
        if self.scales is not None:
            sd = np.array([self.scales[0]] * k + [self.scales[1]] * (k - 1))
            lp = -0.5 * np.sum((v / sd[None, :, None]) ** 2, axis=(1, 2))
        else:
            norms = np.maximum(np.linalg.norm(v, axis=-1), 1e-300)
            lp = -(d - self.power) * np.sum(np.log(norms), axis=1)
        return np.where(in_support(theta, self.spec, self.bound), lp, -np.inf)

    def sample(self, rng: np.random.Generator, size: int) -> Array:
        k, d = self.spec.modes, self.spec.features
        if self.scales is None:
            x = rng.standard_normal((size, 2 * k - 1, d))
            x /= np.linalg.norm(x, axis=-1, keepdims=True)
            x *= self.bound * rng.random((size, 2 * k - 1, 1)) ** (1.0 / self.power)
            return pack(x[:, :k], _label_order(x[:, k:]))
        kept: list[Array] = []
        while sum(len(a) for a in kept) < size:
            w = rng.standard_normal((2 * size, k, d)) * self.scales[0]
            a = _label_order(rng.standard_normal((2 * size, k - 1, d)) * self.scales[1])
            theta = pack(w, a)
            kept.append(theta[in_support(theta, self.spec, self.bound)])
        return np.concatenate(kept)[:size]


def make_prior(name: str):  # noqa: ANN201
    """The prior called ``name`` (one of :data:`PRIORS`)."""
    if name == "uniform":
        return BoundedUniformPrior(SPEC, DEFAULT_BOUND)
    if name in ("norm1", "norm2"):
        return ShapedPrior(SPEC, power=float(name[-1]))
    if name == "gauss1":
        return ShapedPrior(SPEC, scales=(1.0, np.sqrt(2.0)))
    if name == "gauss2":
        return ShapedPrior(SPEC, scales=(2.0, 2.0))
    raise SystemExit(f"unknown prior {name!r}: one of {', '.join(PRIORS)}")


def _job(job: tuple) -> dict:
    prior_name, seed, index, truths, queries, size, samples = job
    feats = random_feature_database(size, SPEC, np.random.default_rng([seed, 7]))
    truth_rng = np.random.default_rng(truths_seed(seed))
    if truths == "prior":
        truth = BoundedUniformPrior(SPEC, DEFAULT_BOUND).sample(truth_rng, index + 1)[index]
    else:
        truth = ground_truths(SPEC, index + 1, truth_rng)[index]
    config = ExperimentConfig(user="noisy", queries=queries, samples=samples, seed=seed,
                              threads=1, screen=Screening(), prior_bound=DEFAULT_BOUND,
                              sampler_options={"mode_jumps": True})  # fmt: skip
    last: dict = {}
    rows = run_truth(feats, truth, SPEC, config, np.random.default_rng(truth_seed(seed, index)),
                     prior=make_prior(prior_name),
                     finished=lambda _i, post, _a: last.update(post=post))  # fmt: skip
    post = last["post"]
    named = reported_naming(post.samples, post.weights, SPEC)
    r = alignment(named.samples, truth, SPEC, named.weights)
    own = best_relabelling(named.samples, named.weights, truth, SPEC, r)[0] == (0, 1)
    return {"prior": prior_name, **rows[-1], "named_as_truth": float(own)}


def main(argv: list[str] | None = None) -> int:
    """Run every prior on the seeds' truths and print the table."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--priors", nargs="+", default=list(PRIORS), choices=PRIORS)
    p.add_argument("--seeds", nargs="+", type=int, required=True)
    p.add_argument("--truths-per-seed", type=int, default=10)
    p.add_argument("--truths", choices=("paper", "prior"), default="paper")
    p.add_argument("--queries", type=int, default=40)
    p.add_argument("--database-size", type=int, default=10_000)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args(argv)
    setup = (args.truths, args.queries, args.database_size, args.samples)
    jobs = [(name, seed, i, *setup) for name in args.priors for seed in args.seeds
            for i in range(args.truths_per_seed)]  # fmt: skip
    with Pool(args.workers) as pool:
        rows = pool.map(_job, jobs, chunksize=1)
    cols = ("r_w1", "r_w2", "r_alpha1", "rn_w1", "rn_w2", "rn_alpha1")
    print("| prior | truths | r as reported w1 / w2 / α1 | up to naming | naming certainty "
          "| named as the truth |\n|---|---|---|---|---|---|")  # fmt: skip
    for name in args.priors:
        mine = [r for r in rows if r["prior"] == name]
        v = {c: np.array([float(r[c]) for r in mine]) for c in (*cols, "naming_certainty")}
        se = {c: v[c].std(ddof=1) / np.sqrt(len(mine)) if len(mine) > 1 else 0.0 for c in cols}
        own = np.mean([r["named_as_truth"] for r in mine])
        rep = " / ".join(f"{v[c].mean():.2f} ± {se[c]:.2f}" for c in cols[:3])
        upto = " / ".join(f"{v[c].mean():.2f}" for c in cols[3:])
        cert = v["naming_certainty"].mean()
        print(f"| {name} | {len(mine)} | {rep} | {upto} | {cert:.2f} | {own:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
