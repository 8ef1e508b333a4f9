"""How close the ŵ_j of a rating item are to the truth's modes (issue 29, item 1).

Reads the ``posterior.npz`` of an ``rdyn simulate`` run (every truth's last posterior as
float32 samples, as the server stores them) and prints, over the truths, mean ± SE and the
worst truth of cos(ŵ_j, w_j*) (the mean over the modes under the truth's best relabelling) for
ŵ_j as a rating item takes it (the posterior mean in the reported naming:
``app.core.naming.reported_naming``, the server's ``snapshots.named``) and as before issue 29
(the plain posterior mean), and the naming certainty. Then how well that certainty is
calibrated: per band of certainty, the share of truths whose reported naming is the truth's
own (the relabelling of the truth that fits the reported modes best is the identity). Several
files are pooled.

    PYTHONPATH=$PWD python -m app.cli simulate --world random --truths 30 --seed 101 \\
        --samples 1000 --threads 1 --user noisy --queries 40 --acquisition information \\
        --screen 128:256 --no-evidence --out results/naming-101 --quiet
    PYTHONPATH=$PWD python scripts/rating_weights_alignment.py results/naming-101/posterior.npz
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np

from app.core.metrics import alignment
from app.core.model import Array, ModelSpec, unpack
from app.core.naming import best_relabelling, reported_naming

BANDS = ((0.0, 0.7), (0.7, 0.9), (0.9, 0.99), (0.99, 1.0))  # of naming certainty


def mode_cosine(w_hat: Array, w_true: Array) -> float:
    """Mean over the modes of cos(ŵ_j, w*_σ(j)) under the relabelling σ that maximises it."""
    k = w_true.shape[0]

    def cos(a: Array, b: Array) -> float:
        return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))

    return max(
        float(np.mean([cos(w_hat[j], w_true[o[j]]) for j in range(k)]))
        for o in itertools.permutations(range(k))
    )


def named_as_truth(named_samples: Array, weights: Array, truth: Array, spec: ModelSpec) -> bool:
    """Whether the reported naming is the truth's own: the relabelling of the truth that fits
    the reported samples best (highest mean r(w)) is the identity."""
    r = alignment(named_samples, truth, spec, weights)
    order, _ = best_relabelling(named_samples, weights, truth, spec, r)
    return order == tuple(range(spec.modes))


def calibration(certainty: Array, correct: Array) -> list[tuple[str, int, float, float]]:
    """Per band of :data:`BANDS`: its label, how many truths, their mean certainty and the
    share named as the truth (a calibrated certainty has the two equal)."""
    rows = []
    for lo, hi in BANDS:
        inside = (certainty >= lo) & ((certainty < hi) if hi < 1.0 else (certainty <= hi))
        if np.any(inside):
            band = f"[{lo}, {hi}{']' if hi == 1.0 else ')'}"
            mean_cert, share = float(certainty[inside].mean()), float(correct[inside].mean())
            rows.append((band, int(inside.sum()), mean_cert, share))
    return rows


def main() -> None:
    """Print the tables of one or several runs' ``posterior.npz``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("posteriors", nargs="+", help="posterior.npz of rdyn simulate runs")
    parser.add_argument("--modes", type=int, default=2)
    parser.add_argument("--subqueries", type=int, default=2)
    args = parser.parse_args()
    out: dict[str, list[float]] = {"reported naming": [], "plain mean": [], "naming certainty": []}
    correct: list[bool] = []
    for path in args.posteriors:
        data = np.load(path)
        k = args.modes
        d = data["truths"].shape[1] // (2 * k - 1)
        spec = ModelSpec.create(k, d, args.subqueries)
        for samples, weights, truth in zip(
            data["samples"], data["weights"], data["truths"], strict=True
        ):
            x = samples.astype(float)
            wts = np.asarray(weights, dtype=float) / np.sum(weights)
            named = reported_naming(x, wts, spec)
            w_true = unpack(truth[None], k, d)[0][0]
            out["reported naming"].append(
                mode_cosine(unpack(named.mean()[None], k, d)[0][0], w_true)
            )
            out["plain mean"].append(mode_cosine(unpack((wts @ x)[None], k, d)[0][0], w_true))
            out["naming certainty"].append(named.certainty)
            correct.append(named_as_truth(named.samples, wts, truth.astype(float), spec))
    print("| ŵ_j | mean ± SE | worst truth |\n|---|---|---|")
    for name, values in out.items():
        v = np.array(values)
        se = v.std(ddof=1) / np.sqrt(len(v))
        print(f"| {name} | {v.mean():.3f} ± {se:.3f} | {v.min():.3f} (#{int(v.argmin())}) |")
    cert, ok = np.array(out["naming certainty"]), np.array(correct, dtype=float)
    print(f"\n{len(ok)} truths: mean naming certainty {cert.mean():.3f}, "
          f"named as the truth {ok.mean():.3f}")  # fmt: skip
    print("| naming certainty | truths | mean certainty | named as the truth |\n|---|---|---|---|")
    for band, n, mean_cert, share in calibration(cert, ok):
        print(f"| {band} | {n} | {mean_cert:.3f} | {share:.3f} |")


if __name__ == "__main__":
    main()
