"""How close the ŵ_j of a rating item are to the truth's modes (issue 29, item 1).

Reads the ``posterior.npz`` of an ``rdyn simulate`` run (every truth's last posterior as
float32 samples, as the server stores them) and prints, over the truths, mean ± SE and the
worst truth of cos(ŵ_j, w_j*) (the mean over the modes under the truth's best relabelling) for
ŵ_j as a rating item takes it (the posterior mean in the reported naming:
``app.core.naming.reported_naming``, the server's ``snapshots.named``) and as before issue 29
(the plain posterior mean), and the naming certainty.

    PYTHONPATH=$PWD python -m app.cli simulate --world random --truths 30 --seed 101 \\
        --samples 1000 --threads 1 --user noisy --queries 40 --acquisition information \\
        --screen 128:256 --no-evidence --out results/naming-101 --quiet
    PYTHONPATH=$PWD python scripts/rating_weights_alignment.py results/naming-101/posterior.npz
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from app.core.model import Array, ModelSpec, unpack
from app.core.naming import reported_naming


def mode_cosine(w_hat: Array, w_true: Array) -> float:
    """Mean over the modes of cos(ŵ_j, w*_σ(j)) under the relabelling σ that maximises it."""
    k = w_true.shape[0]

    def cos(a: Array, b: Array) -> float:
        return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))

    return max(
        float(np.mean([cos(w_hat[j], w_true[o[j]]) for j in range(k)]))
        for o in itertools.permutations(range(k))
    )


def main() -> None:
    """Print the table of one run's ``posterior.npz``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("posteriors", help="posterior.npz of an rdyn simulate run")
    parser.add_argument("--modes", type=int, default=2)
    parser.add_argument("--subqueries", type=int, default=2)
    args = parser.parse_args()
    data = np.load(args.posteriors)
    k = args.modes
    d = data["truths"].shape[1] // (2 * k - 1)
    spec = ModelSpec.create(k, d, args.subqueries)
    out: dict[str, list[float]] = {"reported naming": [], "plain mean": [], "naming certainty": []}
    for samples, weights, truth in zip(
        data["samples"], data["weights"], data["truths"], strict=True
    ):
        x = samples.astype(float)
        named = reported_naming(x, weights, spec)
        w_true = unpack(truth[None], k, d)[0][0]
        out["reported naming"].append(mode_cosine(unpack(named.mean()[None], k, d)[0][0], w_true))
        out["plain mean"].append(mode_cosine(unpack((weights @ x)[None], k, d)[0][0], w_true))
        out["naming certainty"].append(named.certainty)
    print("| ŵ_j | mean ± SE | worst truth |\n|---|---|---|")
    for name, values in out.items():
        v = np.array(values)
        se = v.std(ddof=1) / np.sqrt(len(v))
        print(f"| {name} | {v.mean():.3f} ± {se:.3f} | {v.min():.3f} (#{int(v.argmin())}) |")


if __name__ == "__main__":
    main()
