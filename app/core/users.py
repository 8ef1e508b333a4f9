"""Simulated users with known reward dynamics, answering hierarchical queries sub-query by
sub-query and changing mode as the model says (eqs. 2-4).
"""

from __future__ import annotations

import numpy as np

from app.core.model import (
    Array,
    ModelSpec,
    choice_probabilities,
    mode_utilities,
    pack,
    transition_matrices,
    unpack,
)


def canonical_truth(w: Array, alpha: Array) -> Array:
    """Relabel modes so that β_{1,1} > ... > β_{k,1} (the prior's label-switching order).

    w: (k, d), alpha: (k-1, d) with β_k = 0. Relabelling changes no probability of the model.
    Returns flat parameters (P,).
    """
    w, alpha = np.asarray(w, dtype=float), np.asarray(alpha, dtype=float)
    beta = np.vstack([alpha, np.zeros((1, w.shape[1]))])
    order = np.argsort(-beta[:, 0], kind="stable")
    w, beta = w[order], beta[order]
    return pack(w[None], (beta[:-1] - beta[-1])[None])[0]


def draw_ground_truth(spec: ModelSpec, rng: np.random.Generator) -> Array:
    """A ground truth with w_j, β_j entries ~ N(0, 1) (the paper), in label-switching order."""
    k, d = spec.modes, spec.features
    w = rng.standard_normal((k, d))
    beta = rng.standard_normal((k, d))
    return canonical_truth(w, beta[:-1] - beta[-1])


class SimulatedUser:
    """A user with true parameters ``theta`` (P,).

    ``kind="oracle"`` always takes the more probable mode and the more probable answer (ties
    broken at random); ``kind="noisy"`` samples both from the model.
    """

    def __init__(self, theta: Array, spec: ModelSpec, kind: str, rng: np.random.Generator) -> None:
        if kind not in ("oracle", "noisy"):
            raise ValueError("user kind must be 'oracle' or 'noisy'")
        self.theta, self.spec, self.kind, self.rng = np.asarray(theta, float), spec, kind, rng
        w, alpha = unpack(self.theta[None], spec.modes, spec.features)
        self.w, self.beta = w, mode_utilities(alpha)
        self.modes_visited: list[list[int]] = []

    def answer(self, query: Array) -> Array:
        """Answer one hierarchical query (2**(s+1)-1, d); returns answers (s,) in {0 = A, 1 = B}."""
        node = 0
        mode = self._pick(self.spec.initial)
        answers, modes = [], []
        for _ in range(self.spec.subqueries):
            T = transition_matrices(query[node], self.beta, self.spec.G)[0]  # (k, k)
            mode = self._pick(T[mode])
            pA = choice_probabilities(query[2 * node + 1], query[2 * node + 2], self.w)[0, mode]
            a = 0 if self._pick(np.array([pA, 1.0 - pA])) == 0 else 1
            answers.append(a)
            modes.append(mode)
            node = 2 * node + 1 + a
        self.modes_visited.append(modes)
        return np.array(answers, dtype=np.int64)

    def _pick(self, p: Array) -> int:
        if self.kind == "noisy":
            return int(self.rng.choice(p.size, p=p / p.sum()))
        best = np.flatnonzero(np.isclose(p, p.max(), rtol=0, atol=1e-12))
        return int(best[0] if best.size == 1 else self.rng.choice(best))
