"""A measured ceiling for issue 29: how well can 40 answers of a noisy user teach the model when
the queries are chosen by a selector that knows the truth?

The "oracle selector" asks, among the database's queries not yet asked, the one whose answer is
expected to say the most about the truth against the current posterior: the expected log
likelihood ratio E_{a ~ p(a | θ*, q)} [log p(a | θ*, q) − log p̄(a | q)] (the KL divergence of
the posterior predictive p̄ from the truth's answer distribution; p̄ on ``--draws`` posterior
draws). The posterior, the simulated user and the truths are those of ``rdyn simulate`` (same
seed: same truths, same random-feature database), so its r is a ceiling to set beside the
product's selection on the same truths. Rows also hold ``what_cos``: the cosine of a rating
item's ŵ_j (the posterior mean in the reported naming) with the truth's w_j, the mean over the
modes under the truth's best relabelling (as ``scripts/rating_weights_alignment.py``).

    python scripts/ceiling_selector.py --truths 30 --seed 101 --user noisy --queries 40 \
        --out /tmp/ceiling.csv
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from pathlib import Path

import numpy as np
from rating_weights_alignment import mode_cosine  # scripts/, beside this one

from app.core.experiment import ground_truths, random_feature_database, truth_seed, truths_seed
from app.core.likelihood import AnswerData
from app.core.metrics import alignment
from app.core.model import ModelSpec, unpack
from app.core.naming import r_up_to_naming, reported_naming
from app.core.priors import DEFAULT_BOUND, BoundedUniformPrior
from app.core.samplers import SequentialMonteCarlo, systematic_resample
from app.core.users import SimulatedUser


def leaf_probabilities2(features: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """P(answer tuple) (N, M, 4) for k = 2, s = 2, uniform G (eq. 9) by matrix products."""
    d = features.shape[2]
    inner = np.arange(3)
    delta = (features[:, 2 * inner + 1] - features[:, 2 * inner + 2]).reshape(-1, d)
    parent = features[:, inner].reshape(-1, d)
    with np.errstate(over="ignore"):  # exp overflows to inf: the probability is 0 or 1
        s1 = 1.0 / (1.0 + np.exp(-(delta @ theta[:, :d].T)))
        s2 = 1.0 / (1.0 + np.exp(-(delta @ theta[:, d : 2 * d].T)))
        p1 = 1.0 / (1.0 + np.exp(-(parent @ theta[:, 2 * d : 3 * d].T)))
    pa = (p1 * s1 + (1.0 - p1) * s2).reshape(features.shape[0], 3, -1).transpose(0, 2, 1)
    a, b, c = pa[..., 0], pa[..., 1], pa[..., 2]
    return np.stack([a * b, a * (1 - b), (1 - a) * c, (1 - a) * (1 - c)], axis=-1)


def run_truth(features, truth, spec, args, rng) -> dict:  # noqa: ANN001
    """One truth through ``args.queries`` oracle-selected queries; r at the checkpoints."""
    prior = BoundedUniformPrior(spec, bound=DEFAULT_BOUND)
    smc = SequentialMonteCarlo(prior, n_particles=args.samples, rng=rng, mode_jumps=True)
    user = SimulatedUser(truth, spec, args.user, rng)
    data = AnswerData(spec)
    post = smc.update(data)
    p_true = leaf_probabilities2(features, truth[None])[:, 0]  # (N, 2**s)
    asked = np.zeros(features.shape[0], dtype=bool)
    f32 = features.astype(np.float32)
    out = {}
    for it in range(1, args.queries + 1):
        draws = post.samples[systematic_resample(post.weights, rng, args.draws)]
        p_bar = leaf_probabilities2(f32, draws.astype(np.float32)).mean(axis=1)
        p_bar = np.maximum(p_bar.astype(float), 1e-12)  # float32 underflow: no infinite scores
        score = np.sum(p_true * (np.log(p_true + 1e-300) - np.log(p_bar)), axis=1)
        score[asked] = -np.inf
        q = int(np.argmax(score))
        asked[q] = True
        data.append(features[q], user.answer(features[q]))
        post = smc.update(data)
        if it in args.at:
            named = reported_naming(post.samples, post.weights, spec)
            r = alignment(named.samples, truth, spec, named.weights)
            rn = r_up_to_naming(post.samples, post.weights, truth, spec)
            out[it] = {
                **{f"r_{k}": v for k, v in r.items()},
                **{f"rn_{k}": v for k, v in rn.items()},
            }
            out[it]["naming_certainty"] = named.certainty
            w_hat = unpack(named.mean()[None], spec.modes, spec.features)[0][0]
            w_true = unpack(truth[None], spec.modes, spec.features)[0][0]
            out[it]["what_cos"] = mode_cosine(w_hat, w_true)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--truths", type=int, default=30)
    p.add_argument("--seed", type=int, default=101)
    p.add_argument("--user", choices=("oracle", "noisy"), default="noisy")
    p.add_argument("--queries", type=int, default=40)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--draws", type=int, default=64, help="posterior draws of p̄")
    p.add_argument("--database-size", type=int, default=10000)
    p.add_argument("--database", type=Path, help="a driving query database (default: random)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    args.at = sorted(q for q in {10, 20, args.queries} if q <= args.queries)
    spec = ModelSpec.create(2, 5, 2)
    if args.database is None:
        rng = np.random.default_rng([args.seed, 7])
        features = random_feature_database(args.database_size, spec, rng)
    else:  # the driving world, as rdyn simulate --world driving --database
        from app.driving.querydb import QueryDatabase

        features = QueryDatabase.load(args.database).features
    truths = ground_truths(spec, args.truths, np.random.default_rng(truths_seed(args.seed)))
    rows = []
    start = time.perf_counter()
    for i, truth in enumerate(truths):
        rng = np.random.default_rng(truth_seed(args.seed, i))
        for it, r in run_truth(features, truth, spec, args, rng).items():
            rows.append({"truth": i, "iteration": it, **r})
        print(f"truth {i} done, {time.perf_counter() - start:.0f} s", flush=True)
    with args.out.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    for it in args.at:
        sel = [r for r in rows if r["iteration"] == it]
        parts = []
        for col in ("r_w1", "r_w2", "r_alpha1", "rn_w1", "rn_w2", "rn_alpha1", "what_cos"):
            v = [r[col] for r in sel]
            se = statistics.stdev(v) / len(v) ** 0.5 if len(v) > 1 else 0.0
            parts.append(f"{col} {statistics.mean(v):.3f}±{se:.3f} (worst {min(v):.2f})")
        print(f"{it} queries: " + ", ".join(parts))
    print(f"wall {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
