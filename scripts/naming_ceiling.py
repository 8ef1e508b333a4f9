"""The ceiling of r *as the tool reports it* (one naming of the modes against the truth's labels)
for a session of Q queries, whatever the query selection (issue 29).

The truth's labels follow the prior's label order β_{1,1} > β_{2,1} (k = 2: the sign of α_1[0]).
Whether a posterior can name the modes as the truth does depends on how well answers tell the
truth θ* from its twin θ*' with α_1[0] negated (the same modes, named the other way round in
the label order). Even an ideal learner that knew everything but the naming, asked the Q
queries of the database most informative about it (largest KL(p(a | θ*, q) ‖ p(a | θ*', q)),
each a distinct query) and decided the naming by the likelihood ratio, names it right with
probability Φ(√(K/2)), K the summed KL (the log-likelihood ratio's mean; its variance is about
2K when the two answer laws are close). Reporting the truth exactly when right and its twin's
relabelling when wrong gives per truth

    r(w_j) ≤ P + (1 − P)·cos(w_j*, w_{3−j}*),   r(α) ≤ P + (1 − P)·cos(α*, [α0*, −α*_rest]).

Averaged over truths drawn as ``rdyn simulate`` draws them (N(0, 1) entries, random features
in [−1, 1], k = 2, s = 2, d = 5), this bounds what any selection can report after Q queries.

    python scripts/naming_ceiling.py --truths 1000 --seed 5 --queries 40
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from app.core.experiment import ground_truths, random_feature_database
from app.core.model import ModelSpec, answer_probabilities_factorised


def cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--truths", type=int, default=1000)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--queries", type=int, default=40)
    p.add_argument("--database-size", type=int, default=10000)
    args = p.parse_args()
    spec = ModelSpec.create(2, 5, 2)
    d = spec.features
    feats = random_feature_database(args.database_size, spec, np.random.default_rng([args.seed, 7]))
    truths = ground_truths(spec, args.truths, np.random.default_rng(args.seed))
    rw, ra, pc, unresolved = [], [], [], 0
    for t in truths:
        twin = t.copy()
        twin[2 * d] = -twin[2 * d]
        probs = answer_probabilities_factorised(feats, np.stack([t, twin]), spec)
        kl = np.sum(probs[:, 0] * np.log(probs[:, 0] / probs[:, 1]), axis=1)
        K = float(np.sort(kl)[::-1][: args.queries].sum())
        P = 0.5 * (1.0 + math.erf(math.sqrt(K / 2.0) / math.sqrt(2.0)))
        w1, w2, alpha = t[:d], t[d : 2 * d], t[2 * d :]
        swapped_alpha = np.concatenate([alpha[:1], -alpha[1:]])
        rw.append(P + (1 - P) * cos(w1, w2))
        ra.append(P + (1 - P) * cos(alpha, swapped_alpha))
        pc.append(P)
        unresolved += K < 3.0
    n = len(truths)

    def line(name: str, v: list[float]) -> str:
        return f"{name} {np.mean(v):.3f} ± {np.std(v, ddof=1) / math.sqrt(n):.3f}"

    print(f"{n} truths (seed {args.seed}), {args.queries} queries, database {args.database_size}:")
    print(line("P(naming right)", pc), "|", line("ceiling r(w)", rw), "|", line("ceiling r(α)", ra))
    print(
        f"truths whose best {args.queries} queries carry < 3 nats about the naming: "
        f"{unresolved} ({100 * unresolved / n:.0f} %)"
    )


if __name__ == "__main__":
    main()
