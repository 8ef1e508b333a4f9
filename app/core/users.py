"""Simulated users with known reward dynamics, answering hierarchical queries sub-query by
sub-query and changing mode as the model says (eqs. 2-4).
"""

from __future__ import annotations

import numpy as np

from app.core.model import (
    Array,
    ModelSpec,
    choice_probabilities,
    mode_biases,
    mode_utilities,
    pack,
    same_probability,
    sigmoid,
    transition_matrices,
    unpack,
)
from app.core.priors import BIAS_BOUND


def canonical_truth(w: Array, alpha: Array, bias: Array | None = None) -> Array:
    """Relabel modes so that β_{1,1} > ... > β_{k,1} (the prior's label-switching order).

    w: (k, d), alpha: (k-1, d) with β_k = 0, bias: None or the mode biases b (k-1,) with
    b_k = 0 (relabelled with their modes). Relabelling changes no probability of the model.
    Returns flat parameters (P,).
    """
    w, alpha = np.asarray(w, dtype=float), np.asarray(alpha, dtype=float)
    beta = np.vstack([alpha, np.zeros((1, w.shape[1]))])
    order = np.argsort(-beta[:, 0], kind="stable")
    w, beta = w[order], beta[order]
    if bias is None:
        return pack(w[None], (beta[:-1] - beta[-1])[None])[0]
    c = np.append(np.asarray(bias, dtype=float).reshape(-1), 0.0)[order]
    return pack(w[None], (beta[:-1] - beta[-1])[None], (c[:-1] - c[-1])[None])[0]


def draw_ground_truth(spec: ModelSpec, rng: np.random.Generator) -> Array:
    """A ground truth with w_j, β_j entries ~ N(0, 1) (the paper), in label-switching order.

    With ``spec.mode_bias`` the constants c_j of the mode utilities are N(0, 1) too (a constant
    feature's weight, drawn like β's), so b_j = c_j − c_k; they are drawn after w and β.
    """
    k, d = spec.modes, spec.features
    w = rng.standard_normal((k, d))
    beta = rng.standard_normal((k, d))
    if not spec.mode_bias:
        return canonical_truth(w, beta[:-1] - beta[-1])
    c = rng.standard_normal(k)
    return canonical_truth(w, beta[:-1] - beta[-1], c[:-1] - c[-1])


class SimulatedUser:
    """A user with true parameters ``theta`` (P,).

    ``kind="oracle"`` always takes the more probable mode and the more probable answer (ties
    broken at random); ``kind="noisy"`` samples both from the model. With ``spec.weak_threshold``
    the user can answer "about the same" (by eq. 2 with the threshold, see
    :mod:`app.core.model`) and the query then continues with A or B drawn 50/50. ``lapse``: the
    probability that a sub-query is answered uniformly at random among the answers offered
    instead (the mode still moves as the model says). The model's own lapse rate
    ``spec.lapse`` plays no part here: it is what the learner assumes, not what the user does.
    """

    def __init__(
        self,
        theta: Array,
        spec: ModelSpec,
        kind: str,
        rng: np.random.Generator,
        lapse: float = 0.0,
    ) -> None:
        if kind not in ("oracle", "noisy"):
            raise ValueError("user kind must be 'oracle' or 'noisy'")
        if not (np.isfinite(lapse) and 0.0 <= lapse <= 1.0):
            raise ValueError(f"a user's lapse rate must be in [0, 1], got {lapse}")
        self.theta, self.spec, self.kind, self.rng = np.asarray(theta, float), spec, kind, rng
        self.lapse = float(lapse)
        w, alpha = unpack(self.theta[None], spec.modes, spec.features)
        self.w, self.beta = w, mode_utilities(alpha)
        self.bias = mode_biases(self.theta[None], spec)  # (1, k) or None
        self.modes_visited: list[list[int]] = []

    def answer(self, query: Array) -> Array:
        """Answer one hierarchical query (2**(s+1)-1, d); returns answer codes (s,): 0 = A,
        1 = B, and with the weak answer 2 / 3 = "about the same", continued with A / B."""
        node = 0
        mode = self._pick(self.spec.initial)
        answers, modes = [], []
        for _ in range(self.spec.subqueries):
            T = transition_matrices(query[node], self.beta, self.spec.G, self.bias)[0]  # (k, k)
            mode = self._pick(T[mode])
            a = self._answer(query[2 * node + 1], query[2 * node + 2], mode)
            answers.append(a)
            modes.append(mode)
            node = 2 * node + 1 + a % 2
        self.modes_visited.append(modes)
        return np.array(answers, dtype=np.int64)

    def _answer(self, phi_a: Array, phi_b: Array, mode: int, weak: bool | None = None) -> int:
        """One sub-query's answer code in mode ``mode``; ``weak``: whether "about the same" is
        offered (None: as the spec says; False: A or B by eq. 2 even if the spec has it)."""
        if not (self.spec.weak if weak is None else weak):
            pA = choice_probabilities(phi_a, phi_b, self.w)[0, mode]
            p = np.array([pA, 1.0 - pA])
        else:
            x = float(self.w[0, mode] @ (phi_a - phi_b))
            p = weak_answer_probabilities(x, self.spec.weak_threshold)
        if self.lapse and self.rng.random() < self.lapse:
            a = int(self.rng.integers(p.size))
        else:
            a = self._pick(p)
        if a == 2:  # "about the same": the query continues with A or B, 50/50
            a += int(self.rng.integers(2))
        return a

    def _pick(self, p: Array) -> int:
        if self.kind == "noisy":
            return int(self.rng.choice(p.size, p=p / p.sum()))
        best = np.flatnonzero(np.isclose(p, p.max(), rtol=0, atol=1e-12))
        return int(best[0] if best.size == 1 else self.rng.choice(best))


def weak_answer_probabilities(x: float, delta: float) -> Array:
    """[P(A), P(B), P(same)] of one sub-query from x = w·(φ_A − φ_B) and the threshold δ:
    σ(x − δ), σ(−x − δ) and the rest (Bıyık et al. 2019's weak comparison)."""
    p = sigmoid(np.array([x - delta, -x - delta]))
    return np.append(p, same_probability(np.array(x), delta))


def mode_one_likelihood(theta: Array, spec: ModelSpec, trajectories: Array) -> float:
    """Mean probability of mode 1 after the given trajectories (n, d): p(m = M_1) (Fig. 4).

    Uses the first row of G; for a rows-equal G (the paper's case) this is exact.
    """
    theta = np.asarray(theta, dtype=float)[None]
    beta = mode_utilities(unpack(theta, spec.modes, spec.features)[1])
    T = transition_matrices(trajectories, beta, spec.G, mode_biases(theta, spec))[:, 0]  # (n,k,k)
    return float(T[:, 0, 0].mean())


def truth_with_mode_likelihood(
    spec: ModelSpec,
    trajectories: Array,
    target: float,
    rng: np.random.Generator,
    tolerance: float = 0.01,
    tries: int = 2000,
    bias_bound: float = BIAS_BOUND,
) -> Array:
    """A ground truth whose mean p(m = M_1) over ``trajectories`` (n, d) is ``target``.

    w and β are drawn from N(0, 1) as usual; a draw already within ``tolerance`` is kept,
    otherwise α's length is rescaled by a factor in [1/4, 4] (its direction kept) by bisection
    until the mean mode-1 probability hits the target; directions that cannot reach it are
    redrawn. With ``spec.mode_bias`` α is kept as drawn and the bias b_1 is set instead, by
    bisection within ``bias_bound`` (p(m = M_1) increases with b_1). Used for the paper's
    mode-likelihood experiment (Fig. 4, right).
    """
    if spec.modes != 2:
        raise ValueError("mode likelihoods are defined here for k=2")
    if spec.mode_bias:
        return _truth_by_bias(spec, trajectories, target, rng, tolerance, tries, bias_bound)
    d = spec.features
    for _ in range(tries):
        theta = draw_ground_truth(spec, rng)
        direction = theta[2 * d :].copy()

        def p_at(scale: float, theta: Array = theta, direction: Array = direction) -> float:
            theta[2 * d :] = scale * direction
            return mode_one_likelihood(theta, spec, trajectories)

        if abs(p_at(1.0) - target) <= tolerance:
            return theta
        lo, hi = 0.25, 4.0
        f_lo, f_hi = p_at(lo) - target, p_at(hi) - target
        if f_lo * f_hi > 0:
            continue
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            f_mid = p_at(mid) - target
            lo, hi, f_lo = (mid, hi, f_mid) if f_mid * f_lo > 0 else (lo, mid, f_lo)
        if abs(p_at(0.5 * (lo + hi)) - target) <= tolerance:
            return theta
    raise ValueError(f"no ground truth reaches p(m = M_1) = {target} on these trajectories")


def _truth_by_bias(
    spec: ModelSpec,
    trajectories: Array,
    target: float,
    rng: np.random.Generator,
    tolerance: float,
    tries: int,
    bias_bound: float,
) -> Array:
    """A k = 2 truth with the mode bias: α as drawn, b_1 ∈ [−bias_bound, bias_bound] bisected."""
    last = spec.n_params - 1  # b_1

    for _ in range(tries):
        theta = draw_ground_truth(spec, rng)

        def gap(b: float, theta: Array = theta) -> float:
            theta[last] = b
            return mode_one_likelihood(theta, spec, trajectories) - target

        lo, hi = -bias_bound, bias_bound
        if gap(lo) > 0 or gap(hi) < 0:
            continue
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if gap(mid) < 0 else (lo, mid)
        if abs(gap(0.5 * (lo + hi))) <= tolerance:
            return theta
    raise ValueError(f"no ground truth reaches p(m = M_1) = {target} on these trajectories")
