"""Active query selection over a database of hierarchical queries (Section V).

* volume removal (eq. 11): argmin_q Σ_a (Σ_m P(a | θ_m, q))²  — equivalently argmax of the
  expected removed volume E_a E_θ[1 − P(a | θ, q)];
* information gain: argmax_q I(a; θ) = H(E_θ P(a)) − E_θ H(P(a | θ));
* random: uniform over the queries not yet asked.

Scores are computed in chunks of queries so memory stays bounded for any database size. For
k=2 with a rows-equal G (the paper's case) a fused float32 kernel is used, optionally on
several threads; the float64 forward recursion of :mod:`app.core.model` is the exact path and
its test oracle.
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from app.core.model import Array, ModelSpec, answer_probabilities, unpack

METHODS = ("volume", "information", "random")


@dataclass
class Selection:
    """The chosen query, its score, and the scores of every query (NaN where excluded)."""

    index: int
    score: float
    scores: Array


def scores_from_probabilities(P: Array, weights: Array, method: str) -> Array:
    """Acquisition scores (N,) from answer probabilities P (N, M, 2**s) and weights (M,).

    ``volume`` returns Σ_a (Σ_m w_m P)² (smaller is better, eq. 11 up to the constant M²);
    ``information`` returns the mutual information in nats (larger is better).
    """
    mean = np.einsum("nma,m->na", P, weights)
    if method == "volume":
        return np.sum(mean * mean, axis=1)
    if method == "information":
        return _entropy(mean) - np.einsum("nm,m->n", _entropy(P), weights)
    raise ValueError(f"unknown scored method {method!r}")


def _entropy(p: Array) -> Array:
    """Entropy in nats over the last axis, with 0·log 0 = 0."""
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log(p), 0.0)
    return -terms.sum(axis=-1)


def exact_scores(
    features: Array, theta: Array, weights: Array, spec: ModelSpec, method: str, chunk: int = 128
) -> Array:
    """Scores by the exact float64 forward recursion, chunked over queries."""
    N = features.shape[0]
    out = np.empty(N)
    for start in range(0, N, chunk):
        sl = slice(start, min(start + chunk, N))
        P = answer_probabilities(features[sl], theta, spec, chunk=chunk)
        out[sl] = scores_from_probabilities(P, weights, method)
    return out


class FusedKernel:
    """Float32 scores for k=2, rows-equal G, fused per chunk to stay in cache.

    Per database it precomputes, for every internal node, [Δφ | φ_parent] with Δφ the
    difference between the node's two options; one selection then costs, per chunk of
    queries, one small matrix product against [−w_1, −w_2 | −α] and a handful of in-place
    passes. Chunks are shared between threads (NumPy releases the GIL in its loops).
    """

    def __init__(self, features: Array, spec: ModelSpec) -> None:
        if spec.modes != 2 or not spec.rows_equal:
            raise ValueError("the fused kernel covers k=2 with a rows-equal G")
        self.spec = spec
        internal = np.arange(2**spec.subqueries - 1)
        f = np.asarray(features, dtype=np.float32)
        delta = f[:, 2 * internal + 1] - f[:, 2 * internal + 2]
        self.inputs = np.ascontiguousarray(np.concatenate([delta, f[:, internal]], axis=2))
        self.bias = float(np.log(spec.G[0, 0] / spec.G[0, 1]))
        self.max_input_norm = float(np.linalg.norm(self.inputs, axis=2).max(initial=0.0))

    def _weights(self, theta: Array) -> tuple[Array, bool]:
        """The (2d, 3M) block matrix [[−w1, −w2, 0], [0, 0, −α]] and whether exp may overflow."""
        d = self.spec.features
        w, alpha = unpack(theta, 2, d)
        M = theta.shape[0]
        big = np.zeros((2 * d, 3 * M), dtype=np.float32)
        big[:d, :M], big[:d, M : 2 * M], big[d:, 2 * M :] = -w[:, 0].T, -w[:, 1].T, -alpha[:, 0].T
        bound = self.max_input_norm * float(np.linalg.norm(theta, axis=1).max()) + abs(self.bias)
        return big, bound > 80.0

    def scores(
        self, theta: Array, weights: Array, method: str, chunk: int = 32, threads: int = 2
    ) -> Array:
        """Scores (N,) as in :func:`scores_from_probabilities`, in float32 internally."""
        big, clip = self._weights(theta)
        wt = np.asarray(weights, dtype=np.float32)
        N = self.inputs.shape[0]
        starts = list(range(0, N, chunk))
        out = np.empty(N)

        def run(part: Iterable[int]) -> None:
            for s in part:
                sl = slice(s, min(s + chunk, N))
                out[sl] = self._chunk(sl, big, wt, method, clip)

        if threads > 1 and len(starts) > 1:
            parts = [starts[i::threads] for i in range(threads)]
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(run, parts))
        else:
            run(starts)
        return out

    def _chunk(self, sl: slice, big: Array, wt: Array, method: str, clip: bool) -> Array:
        x = self.inputs[sl]
        n, internal, _ = x.shape
        M = wt.shape[0]
        e = x.reshape(n * internal, -1) @ big  # [−w1·Δφ, −w2·Δφ, −α·φ]
        e[:, 2 * M :] -= self.bias
        if clip:
            np.minimum(e, 80.0, out=e)
        np.exp(e, out=e)
        a1, a2, ea = e[:, :M], e[:, M : 2 * M], e[:, 2 * M :]
        a1 += 1.0
        a2 += 1.0
        # P(A) = p σ1 + (1−p) σ2 with p = 1/(1+ea), σ_j = 1/a_j, over one common denominator.
        num = ea * a1
        num += a2
        ea += 1.0
        ea *= a1
        ea *= a2
        num /= ea
        pA = num.reshape(n, internal, M)
        return _scores_from_node_probabilities(pA, wt, self.spec.subqueries, method)


def _scores_from_node_probabilities(pA: Array, wt: Array, s: int, method: str) -> Array:
    """Scores from P(A) at each internal node, pA (n, 2**s − 1, M) (chain rule over the tree)."""
    n, _, M = pA.shape
    reach = np.ones((n, 1, M), dtype=pA.dtype)  # probability of reaching each node at a depth
    ent = np.zeros((n, M), dtype=pA.dtype) if method == "information" else None
    for depth in range(s):
        first, count = 2**depth - 1, 2**depth
        p = pA[:, first : first + count]
        if ent is not None:
            h = _binary_entropy(p)
            h *= reach
            ent += h.sum(axis=1)
        left = reach * p
        reach = np.stack([left, reach - left], axis=2).reshape(n, 2 * count, M)
    mean = reach @ wt  # (n, 2**s)
    if method == "volume":
        return np.sum(mean.astype(float) ** 2, axis=1)
    if method == "information":
        return _entropy(mean.astype(float)) - (ent @ wt).astype(float)
    raise ValueError(f"unknown scored method {method!r}")


def _binary_entropy(p: Array) -> Array:
    """−p log p − (1−p) log(1−p), clipped away from 0 and 1 for float32."""
    q = np.clip(p, 1e-30, 1.0 - 1e-7)
    r = 1.0 - q
    h = np.log(q)
    h *= q
    np.log(r, out=r)
    r *= 1.0 - q
    h += r
    return np.negative(h, out=h)


class QuerySelector:
    """Chooses the next query from a fixed database with a given acquisition method."""

    def __init__(
        self, features: Array, spec: ModelSpec, method: str = "information", threads: int = 2
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"acquisition must be one of {METHODS}, got {method!r}")
        expected = (spec.n_nodes, spec.features)
        if features.ndim != 3 or features.shape[1:] != expected:
            raise ValueError(f"features must be (N, {expected[0]}, {expected[1]})")
        self.features, self.spec, self.method = np.asarray(features, dtype=float), spec, method
        self.threads = threads
        fast = spec.modes == 2 and spec.rows_equal and method != "random"
        self.kernel = FusedKernel(self.features, spec) if fast else None

    def scores(self, theta: Array, weights: Array | None = None, exact: bool = False) -> Array:
        """Scores of every query (see :func:`scores_from_probabilities`)."""
        weights = _normalised(weights, theta.shape[0])
        if self.kernel is not None and not exact:
            return self.kernel.scores(theta, weights, self.method, threads=self.threads)
        return exact_scores(self.features, theta, weights, self.spec, self.method)

    def select(
        self,
        theta: Array,
        weights: Array | None = None,
        *,
        exclude: Iterable[int] = (),
        rng: np.random.Generator,
        exact: bool = False,
    ) -> Selection:
        """Pick the best query not in ``exclude`` (ties and ``random`` broken with ``rng``)."""
        N = self.features.shape[0]
        excluded = np.zeros(N, dtype=bool)
        excluded[list(exclude)] = True
        if excluded.all():
            raise ValueError("every query in the database has been asked")
        if self.method == "random":
            idx = int(rng.choice(np.flatnonzero(~excluded)))
            return Selection(idx, float("nan"), np.full(N, np.nan))
        scores = self.scores(theta, weights, exact=exact)
        scores[excluded] = np.nan
        key = scores if self.method == "volume" else -scores
        best = np.flatnonzero(key == np.nanmin(key))
        idx = int(best[0] if best.size == 1 else rng.choice(best))
        return Selection(idx, float(scores[idx]), scores)


def _normalised(weights: Array | None, M: int) -> Array:
    if weights is None:
        return np.full(M, 1.0 / M)
    weights = np.asarray(weights, dtype=float)
    return weights / weights.sum()
