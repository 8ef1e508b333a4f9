"""Log-likelihood of a participant's answered hierarchical queries (eqs. 5-6).

Only the answered path of each query matters, so a query is reduced to, per sub-query i, the
features of the previously chosen trajectory (q0 for i=1) and the feature difference between
the chosen and the other option. With the weak answer (``ModelSpec.weak_threshold``) the
"chosen" option of a sub-query answered "about the same" is the one the query continued with
(drawn 50/50, independent of θ), and ``AnswerData.weak`` marks it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
from scipy.special import expit

from app.core.model import (
    Array,
    ModelSpec,
    mode_biases,
    mode_utilities,
    observed_probability,
    path_nodes,
    transition_matrices,
    unpack,
)


class AnswerData:
    """The answered queries of one participant, reduced to what the likelihood needs.

    ``parent`` (Q, s, d): features of the trajectory before each sub-query;
    ``delta`` (Q, s, d): φ(chosen) − φ(other) of each sub-query;
    ``answers`` (Q, s): the option each sub-query continued with (0 = A, 1 = B);
    ``weak`` (Q, s): True where the sub-query was answered "about the same".
    """

    def __init__(self, spec: ModelSpec) -> None:
        self.spec = spec
        d, s = spec.features, spec.subqueries
        self.parent = np.zeros((0, s, d))
        self.delta = np.zeros((0, s, d))
        self.answers = np.zeros((0, s), dtype=np.int64)
        self.weak = np.zeros((0, s), dtype=bool)

    def __len__(self) -> int:
        return self.parent.shape[0]

    @property
    def codes(self) -> Array:
        """The answer codes (Q, s): 0 = A, 1 = B, 2 = same then A, 3 = same then B."""
        return self.answers + 2 * self.weak

    def append(self, features: Array, answers: Array) -> AnswerData:
        """Add queries: features (Q, 2**(s+1)-1, d) or (2**(s+1)-1, d); answers (Q, s) of
        answer codes, in {0, 1} (A, B), or with the weak answer in {0, 1, 2, 3} (2, 3: "about
        the same", continued with A or B)."""
        features = np.asarray(features, dtype=float)
        answers = np.asarray(answers, dtype=np.int64)
        if features.ndim == 2:
            features, answers = features[None], answers.reshape(1, -1)
        s = self.spec.subqueries
        expected = (self.spec.n_nodes, self.spec.features)
        if features.shape[1:] != expected or answers.shape != (features.shape[0], s):
            raise ValueError(
                f"expected features (Q, {expected[0]}, {expected[1]}) and answers (Q, {s}); "
                f"got {features.shape} and {answers.shape}"
            )
        if np.any((answers < 0) | (answers >= self.spec.n_codes)):
            if self.spec.weak:
                raise ValueError(
                    "answers must be 0 (A), 1 (B), 2 (same, then A) or 3 (same, then B)"
                )
            raise ValueError("answers must be 0 (option A) or 1 (option B)")
        branch = answers % 2
        parent, delta = reduce_paths(features, branch, s)
        self.parent = np.concatenate([self.parent, parent])
        self.delta = np.concatenate([self.delta, delta])
        self.answers = np.concatenate([self.answers, branch])
        self.weak = np.concatenate([self.weak, answers >= 2])
        return self

    def subset(self, index: slice | Array) -> AnswerData:
        """A copy holding only the queries selected by ``index``."""
        out = AnswerData(self.spec)
        out.parent, out.delta = self.parent[index], self.delta[index]
        out.answers, out.weak = self.answers[index], self.weak[index]
        return out


def reduce_paths(features: Array, answers: Array, subqueries: int) -> tuple[Array, Array]:
    """Per sub-query parent features and chosen-minus-other differences, (Q, s, d) each."""
    nodes = path_nodes(answers, subqueries)
    chosen = nodes[:, 1:]
    other = np.where(chosen % 2 == 1, chosen + 1, chosen - 1)
    q = np.arange(features.shape[0])[:, None]
    parent = features[q, nodes[:, :-1]]
    delta = features[q, chosen] - features[q, other]
    return parent, delta


def log_likelihood_per_query(theta: Array, data: AnswerData) -> Array:
    """log P(a_1..a_s | θ_m, q) for every answered query and sample: (Q, M) (eq. 6).

    theta: (M, P), P = ``spec.n_params`` (with the mode biases last when ``spec.mode_bias``).
    Each sub-query's answer has the probability of :func:`~app.core.model.observed_probability`
    (the lapse and the weak answer included when the spec has them).
    """
    spec = data.spec
    if len(data) == 0:
        return np.zeros((0, theta.shape[0]))
    G = np.asarray(spec.G, dtype=float)
    kernel = _kernel(G.tobytes(), G.shape, spec.modes, spec.weak)
    if kernel is not None:
        return kernel(theta, data)
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta, bias = mode_utilities(alpha), mode_biases(theta, spec)
    Q, M = len(data), theta.shape[0]
    f = np.broadcast_to(spec.initial, (Q, M, spec.modes))
    total = np.zeros((Q, M))
    for i in range(spec.subqueries):
        T = transition_matrices(data.parent[:, i, None, :], beta, spec.G, bias)[:, 0]  # (Q,M,k,k)
        x = np.einsum("qd,mkd->qmk", data.delta[:, i], w)
        p = observed_probability(x, data.weak[:, i, None, None], spec)
        f = np.einsum("qmj,qmjl->qml", f, T) * p
        norm = f.sum(axis=-1, keepdims=True)
        total += np.log(norm[..., 0])
        f = f / norm
    return total


@functools.lru_cache(maxsize=64)
def _kernel(G: bytes, shape: tuple, modes: int, weak: bool) -> Callable | None:
    """The likelihood of a spec with this G (its bytes and shape), k and answer kind: the
    k = 2 and the other rows-equal factorised forms, the static mixture (G = identity), or
    None for the forward recursion. Cached: the choice is the same for every call."""
    G_ = np.frombuffer(G, dtype=float).reshape(shape)
    if np.allclose(G_, G_[0][None, :]):  # ModelSpec.rows_equal
        if modes == 2:
            return _log_lik_two_modes_weak if weak else _log_lik_two_modes
        return _log_lik_factorised
    if np.array_equal(G_, np.eye(modes)):
        return _log_lik_static
    return None


def _log_lik_static(theta: Array, data: AnswerData) -> Array:
    """G = identity: the mode drawn at q0 (from ``spec.initial``) answers every sub-query, so
    P = Σ_j π_j Π_i σ(w_j·Δ_i), a static mixture (α and the bias do not enter); with a lapse
    rate or the weak answer each factor is :func:`~app.core.model.observed_probability`."""
    spec = data.spec
    w, _ = unpack(theta, spec.modes, spec.features)
    x = np.einsum("qsd,mkd->qsmk", data.delta, w)
    if spec.lapse or spec.weak:
        per_mode = np.log(observed_probability(x, data.weak[:, :, None, None], spec)).sum(axis=1)
    else:
        per_mode = -np.logaddexp(0.0, -x).sum(axis=1)  # log Π_i σ(w_j·Δ_i), (Q, M, k)
    top = per_mode.max(axis=-1, keepdims=True)
    return top[..., 0] + np.log(np.exp(per_mode - top) @ spec.initial)


def _log_lik_factorised(theta: Array, data: AnswerData) -> Array:
    """Rows-equal G: the mode of each sub-query depends only on the previous trajectory."""
    spec = data.spec
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta, bias = mode_utilities(alpha), mode_biases(theta, spec)
    T = transition_matrices(data.parent, beta, spec.G, bias)[..., 0, :]  # (Q, s, M, k)
    x = np.einsum("qsd,mkd->qsmk", data.delta, w)
    p = observed_probability(x, data.weak[:, :, None, None], spec)
    return np.log((T * p).sum(axis=-1)).sum(axis=1)


_CLIP = 350.0  # half of float64's exp range: a product of two such terms stays finite


def _log_lik_two_modes(theta: Array, data: AnswerData) -> Array:
    """k=2, rows-equal G (eq. 9): P = p σ(w_1·Δ) + (1−p) σ(w_2·Δ), p = σ(α·φ + b_1 + log G11/G12)
    (b_1 the mode-utility bias, 0 unless ``spec.mode_bias``).

    Written over one denominator with e_j = exp(−w_j·Δ), e_a = exp(−α·φ − b_1 − log G11/G12),
    which is exact in float64 on the prior's bounded support; matrix products keep it fast.
    Each exponent is clipped to ±350 so that the product e_a (1 + e_1) stays finite (≤ e^700)
    far outside the support too (|w·Δ| there is a few units, so nothing inside it changes).
    With the lapse ε each sub-query's P becomes (1 − ε)·P + ε/2, by ``logaddexp``.
    """
    spec = data.spec
    d, M = spec.features, theta.shape[0]
    bias = np.log(spec.G[0, 0] / spec.G[0, 1])
    delta = data.delta.reshape(-1, d)
    parent = data.parent.reshape(-1, d)
    # log(a2 + ea·a1) − log1p(ea) − log(a1) − log(a2), each step in place (the same numbers
    # as the expression, without its temporaries).
    a1 = _exp_clipped(np.negative(delta @ theta[:, :d].T))
    a1 += 1.0
    a2 = _exp_clipped(np.negative(delta @ theta[:, d : 2 * d].T))
    a2 += 1.0
    exponent = np.negative(parent @ theta[:, 2 * d : 3 * d].T)
    exponent -= bias
    if spec.mode_bias:
        exponent -= theta[:, 3 * d]
    ea = _exp_clipped(exponent)
    logp = np.multiply(ea, a1)
    logp += a2
    np.log(logp, out=logp)
    logp -= np.log1p(ea, out=ea)
    logp -= np.log(a1, out=a1)
    logp -= np.log(a2, out=a2)
    if spec.lapse:
        logp = np.logaddexp(np.log1p(-spec.lapse) + logp, np.log(0.5 * spec.lapse))
    return logp.reshape(len(data), spec.subqueries, M).sum(axis=1)


def _exp_clipped(x: Array) -> Array:
    """exp(clip(x, −350, 350)) in x's own buffer."""
    np.clip(x, -_CLIP, _CLIP, out=x)
    return np.exp(x, out=x)


def _log_lik_two_modes_weak(theta: Array, data: AnswerData) -> Array:
    """k=2, rows-equal G, the weak answer: P = p e_1 + (1 − p) e_2 per sub-query with e_j the
    answer's probability in mode j (:func:`~app.core.model.observed_probability`) and
    p = σ(α·φ + b_1 + log G11/G12), by matrix products (``expit`` is exact on every input)."""
    spec = data.spec
    d, M = spec.features, theta.shape[0]
    delta = data.delta.reshape(-1, d)
    parent = data.parent.reshape(-1, d)
    weak = data.weak.reshape(-1, 1)
    logit = parent @ theta[:, 2 * d : 3 * d].T + np.log(spec.G[0, 0] / spec.G[0, 1])
    if spec.mode_bias:
        logit += theta[:, 3 * d]
    p = expit(logit)
    e1, e2 = (_weak_emission(delta @ theta[:, j * d : (j + 1) * d].T, weak, spec) for j in (0, 1))
    prob = p * e1 + (1.0 - p) * e2
    return np.log(prob).reshape(len(data), spec.subqueries, M).sum(axis=1)


def _weak_emission(x: Array, weak: Array, spec: ModelSpec) -> Array:
    """``observed_probability`` with ``expit``: P(the answer | mode) from x = w·Δ (n, M)."""
    delta = spec.weak_threshold
    strong = expit(x - delta)
    same = -np.expm1(-2.0 * delta) * expit(delta - x) * expit(delta + x)
    p = np.where(weak, same, strong)
    if spec.lapse:
        p = (1.0 - spec.lapse) * p + spec.lapse / 3.0
    return np.where(weak, 0.5 * p, p)


def log_likelihood(theta: Array, data: AnswerData) -> Array:
    """Total log-likelihood of all answered queries for every sample: (M,)."""
    return log_likelihood_per_query(theta, data).sum(axis=0)
