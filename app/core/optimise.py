"""Queries optimised beyond the database: continuous query features in a box.

Where the world lets any feature vector be a trajectory (the random-features world: every
feature of every node in [-1, 1]), the next query need not come from a fixed database. Starting
from the best few queries of a database selection, :func:`optimise_query` maximises the
information gain I(a; θ) = H(E_θ P(a | θ, q)) − E_θ H(P(a | θ, q)) over all
2**(s+1) − 1 nodes × d features of the query with scipy's L-BFGS-B, box-constrained, using the
analytic gradient of :func:`information_and_gradient` (a reverse pass through the forward
recursion of eq. 6, any k, s, G and mode bias; numpy only).

The optimisation works on ``particles`` equally weighted draws from the posterior (systematic
resampling, as a screening does) or on every weighted sample; each optimised query and each
start is then scored on the whole weighted posterior and the best is returned, so the chosen
query's full-posterior score is never below its start's. The driving world has no such box
(a query is a rendered clip), so there only the database (a larger one) can help.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from app.core.model import Array, ModelSpec, mode_biases, mode_utilities, unpack
from app.core.samplers import systematic_resample

_TINY = 1e-300  # floor of a probability inside a logarithm


@dataclass(frozen=True)
class QueryOptimisation:
    """How a query is optimised beyond the database (see the module docstring).

    ``starts``: the best database queries of the selection to start from; ``particles``:
    posterior draws the optimisation works on (None: every weighted sample); ``iterations``:
    L-BFGS-B's iteration limit per start; ``low``/``high``: the box of every feature.
    """

    starts: int = 3
    particles: int | None = 256
    iterations: int = 50
    low: float = -1.0
    high: float = 1.0

    def __post_init__(self) -> None:
        if self.starts < 1 or self.iterations < 1:
            raise ValueError("query optimisation needs starts >= 1 and iterations >= 1")
        if self.particles is not None and self.particles < 1:
            raise ValueError("query optimisation needs particles >= 1 (or None: every sample)")
        if not (np.isfinite(self.low) and np.isfinite(self.high) and self.low < self.high):
            raise ValueError("query optimisation needs a finite box with low < high")


@dataclass
class OptimisedQuery:
    """The query to ask (features (2**(s+1) − 1, d)), its information gain on the whole
    posterior, the database query it started from and that query's score (same measure),
    and the L-BFGS-B evaluations spent over all starts."""

    features: Array
    score: float
    start: int
    start_score: float
    evaluations: int


def answer_probabilities_one(
    x: Array, w: Array, beta: Array, bias: Array | None, spec: ModelSpec
) -> tuple[Array, list]:
    """P(a | θ_m, x) (M, 2**s) of one query x (n_nodes, d) by eq. 6's forward recursion, and
    the intermediates :func:`_backward` needs. w, beta: (M, k, d); bias: (M, k) or None."""
    M, k = w.shape[0], spec.modes
    logG = np.log(np.where(spec.G > 0, spec.G, 1.0))
    mask = spec.G > 0
    f = np.broadcast_to(spec.initial, (M, 1, k))
    cache = []
    for depth in range(spec.subqueries):
        first, count = 2**depth - 1, 2**depth
        parents = np.arange(first, first + count)
        u = _project(x[parents], beta)  # mode utilities after each parent
        if bias is not None:
            u = u + bias[:, None, :]
        logits = np.where(mask, logG + u[..., None, :], -np.inf)  # (M, c, k, k)
        logits = logits - logits.max(axis=-1, keepdims=True)
        T = np.exp(logits)
        T /= T.sum(axis=-1, keepdims=True)
        z = _project(x[2 * parents + 1] - x[2 * parents + 2], w)
        pA = 0.5 * (1.0 + np.tanh(0.5 * z))  # σ(z), stable
        g = (f[..., None] * T).sum(axis=-2)
        cache.append((parents, f, T, pA, g))
        f = np.stack([g * pA, g * (1.0 - pA)], axis=2).reshape(M, 2 * count, k)
    return f.sum(axis=-1), cache


def _backward(coef: Array, cache: list, w: Array, beta: Array, shape: tuple[int, int]) -> Array:
    """Gradient (n_nodes, d) of Σ_{m,a} coef[m, a] P(a | θ_m, x) through the recursion."""
    grad = np.zeros(shape)
    M = coef.shape[0]
    upstream = np.broadcast_to(coef[..., None], coef.shape + (w.shape[1],))  # d/d f_leaf
    for parents, f, T, pA, g in reversed(cache):
        split = upstream.reshape(M, parents.size, 2, -1)
        gA, gB = split[:, :, 0], split[:, :, 1]
        r = gA * pA + gB * (1.0 - pA)  # d/d g
        dz = (gA - gB) * g * pA * (1.0 - pA)  # d/d (w·Δ)
        dphi = _pull(dz, w)
        grad[2 * parents + 1] += dphi
        grad[2 * parents + 2] -= dphi
        Tr = (T * r[..., None, :]).sum(axis=-1)  # d/d f (the parents' messages)
        du = g * r - ((f * Tr)[..., None] * T).sum(axis=-2)
        grad[parents] += _pull(du, beta)
        upstream = Tr
    return grad


def _project(x: Array, v: Array) -> Array:
    """x (c, d) against every v (M, k, d): (M, c, k)."""
    M, k, d = v.shape
    return (v.reshape(M * k, d) @ x.T).reshape(M, k, -1).transpose(0, 2, 1)


def _pull(g: Array, v: Array) -> Array:
    """Σ_{m,k} g[m, c, k] v[m, k, :]: (c, d)."""
    M, c, k = g.shape
    return g.transpose(1, 0, 2).reshape(c, M * k) @ v.reshape(M * k, -1)


def information_and_gradient(
    x: Array, theta: Array, weights: Array, spec: ModelSpec
) -> tuple[float, Array]:
    """I(a; θ) in nats of one query x (2**(s+1) − 1, d) under the weighted samples theta
    (M, P) / weights (M,), and its gradient with respect to x (same shape as x).

    dI/dP_m(a) = w_m (log P_m(a) − log P̄(a)), with P̄ = Σ_m w_m P_m, pushed back through
    the forward recursion (:func:`_backward`).
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (spec.n_nodes, spec.features):
        raise ValueError(f"a query must be ({spec.n_nodes}, {spec.features}), got {x.shape}")
    weights = np.asarray(weights, dtype=float) / np.sum(weights)
    w, alpha = unpack(theta, spec.modes, spec.features)
    beta, bias = mode_utilities(alpha), mode_biases(theta, spec)
    P, cache = answer_probabilities_one(x, w, beta, bias, spec)
    logP = np.log(np.maximum(P, _TINY))
    mean = weights @ P
    logmean = np.log(np.maximum(mean, _TINY))
    info = float(-(mean * logmean).sum() + weights @ (P * logP).sum(axis=1))
    coef = weights[:, None] * (logP - logmean[None, :])
    return info, _backward(coef, cache, w, beta, x.shape)


def information_gain(x: Array, theta: Array, weights: Array, spec: ModelSpec) -> float:
    """I(a; θ) in nats of one query x under the weighted samples (no gradient)."""
    weights = np.asarray(weights, dtype=float) / np.sum(weights)
    w, alpha = unpack(theta, spec.modes, spec.features)
    P, _ = answer_probabilities_one(
        np.asarray(x, float), w, mode_utilities(alpha), mode_biases(theta, spec), spec
    )
    mean = weights @ P
    entropy = -(P * np.log(np.maximum(P, _TINY))).sum(axis=1)
    return float(-(mean * np.log(np.maximum(mean, _TINY))).sum() - weights @ entropy)


def optimise_query(
    start: Array, theta: Array, weights: Array, spec: ModelSpec, options: QueryOptimisation
) -> tuple[Array, int]:
    """L-BFGS-B from ``start`` (clipped into the box) on −I(a; θ) under the given samples;
    returns the best query found (inside the box) and the evaluations spent."""
    shape = (spec.n_nodes, spec.features)
    x0 = np.clip(np.asarray(start, dtype=float), options.low, options.high).ravel()

    def objective(v: Array) -> tuple[float, Array]:
        info, grad = information_and_gradient(v.reshape(shape), theta, weights, spec)
        return -info, -grad.ravel()

    result = minimize(
        objective,
        x0,
        jac=True,
        method="L-BFGS-B",
        bounds=[(options.low, options.high)] * x0.size,
        options={"maxiter": options.iterations},
    )
    best = np.clip(result.x, options.low, options.high).reshape(shape)
    return best, int(result.nfev)


def optimise_selection(
    features: Array,
    scores: Array,
    theta: Array,
    weights: Array,
    spec: ModelSpec,
    options: QueryOptimisation,
    rng: np.random.Generator,
) -> OptimisedQuery:
    """The best query found from the ``options.starts`` best database queries of a selection.

    features: the database (N, 2**(s+1) − 1, d); scores (N,): the selection's information
    gains (NaN where not scored or not allowed, as in :class:`~app.core.acquisition.Selection`).
    The optimisation's draws come from ``rng``; every start and every optimised query is scored
    on all of theta / weights, and the best of them is returned.
    """
    if spec.lapse or spec.weak:
        raise ValueError(
            "query optimisation needs the binary answer model (no lapse, no weak answer)"
        )
    scores = np.asarray(scores, dtype=float)
    if scores.shape != (features.shape[0],) or np.all(np.isnan(scores)):
        raise ValueError("query optimisation needs the scores of a selection over the database")
    order = np.argsort(np.where(np.isnan(scores), np.inf, -scores), kind="stable")
    starts = order[: min(options.starts, int(np.count_nonzero(~np.isnan(scores))))]
    weights = np.asarray(weights, dtype=float) / np.sum(weights)
    draws, draw_weights = theta, weights
    if options.particles is not None and options.particles < theta.shape[0]:
        draws = theta[systematic_resample(weights, rng, options.particles)]
        draw_weights = np.full(options.particles, 1.0 / options.particles)
    found: list[OptimisedQuery] = []
    for idx in starts:
        start_score = information_gain(features[idx], theta, weights, spec)
        x, spent = optimise_query(features[idx], draws, draw_weights, spec, options)
        score = information_gain(x, theta, weights, spec)
        if score < start_score:  # better on the draws, not on the whole posterior: keep start
            x, score = np.array(features[idx], dtype=float), start_score
        found.append(OptimisedQuery(x, score, int(idx), start_score, spent))
    best = found[int(np.argmax([q.score for q in found]))]  # the first of equals
    best.evaluations = sum(q.evaluations for q in found)
    return best
