"""Active query selection over a database of hierarchical queries (Section V).

* volume removal (eq. 11): argmin_q Σ_a (Σ_m P(a | θ_m, q))²  — equivalently argmax of the
  expected removed volume E_a E_θ[1 − P(a | θ, q)];
* information gain: argmax_q I(a; θ) = H(E_θ P(a)) − E_θ H(P(a | θ));
* random: uniform over the queries not yet asked.

A :class:`Screening` makes a selection two-stage (screen every query on a few posterior draws,
rescore the best candidates on the whole posterior) at about a sixth of the cost.

Scores are computed in chunks of queries so memory stays bounded for any database size. For
k=2 with a rows-equal G (the paper's case) a fused float32 kernel is used, optionally on
several worker processes (:mod:`app.core.parallel`); the float64 forward recursion of
:mod:`app.core.model` is the exact path and
its test oracle.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from app.core.model import Array, ModelSpec, answer_probabilities, unpack
from app.core.parallel import ParallelKernel
from app.core.samplers import systematic_resample

METHODS = ("volume", "information", "random")


@dataclass
class Selection:
    """The chosen query, its score, and the scores of every query (NaN where excluded, or
    where a screened selection did not rescore the query; ``screened`` counts those rescored)."""

    index: int
    score: float
    scores: Array
    screened: int | None = None


@dataclass(frozen=True)
class Screening:
    """Two-stage selection: screen, then rescore the best few on the whole posterior.

    Every allowed query is scored on ``particles`` draws from the posterior (systematic
    resampling, so the draws are equally weighted), and the ``candidates`` best of them are
    scored again on all the samples with their weights; the best rescored query is chosen, so
    its score is the full-posterior one. With ``particles`` ≈ M/8 and ``candidates`` ≈ N/40 the
    cost is about a sixth of scoring everything (measured agreement: docs/core.md).
    """

    particles: int = 128
    candidates: int = 256

    def __post_init__(self) -> None:
        if self.particles < 1 or self.candidates < 1:
            raise ValueError("screening needs particles >= 1 and candidates >= 1")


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

    Per database it precomputes, for every internal node n of every query, the difference
    Δφ_n between the node's two options and the node's own features φ_n (the trajectory the
    mode transition depends on). A selection then costs, per chunk of queries, three small
    matrix products against −w_1, −w_2, −α and a handful of in-place passes over
    preallocated per-thread buffers; chunks are shared between threads (NumPy releases the
    GIL inside its loops).
    """

    def __init__(self, features: Array, spec: ModelSpec) -> None:
        if spec.modes != 2 or not spec.rows_equal:
            raise ValueError("the fused kernel covers k=2 with a rows-equal G")
        self.spec = spec
        internal = np.arange(2**spec.subqueries - 1)
        f = np.asarray(features, dtype=np.float32)
        self.delta = np.ascontiguousarray(f[:, 2 * internal + 1] - f[:, 2 * internal + 2])
        self.parent = np.ascontiguousarray(f[:, internal])
        self.bias = float(np.log(spec.G[0, 0] / spec.G[0, 1]))
        norms = [np.linalg.norm(x, axis=2).max(initial=0.0) for x in (self.delta, self.parent)]
        self.max_input_norm = float(max(norms))

    def scores(
        self,
        theta: Array,
        weights: Array,
        method: str,
        chunk: int = 32,
        threads: int = 1,
        rows: Array | None = None,
    ) -> Array:
        """Scores (N,) as in :func:`scores_from_probabilities`, in float32 internally.

        ``rows``: score only these queries (in this order); ``chunk``: queries per pass.
        """
        if method not in ("volume", "information"):
            raise ValueError(f"unknown scored method {method!r}")
        d = self.spec.features
        w, alpha = unpack(theta, 2, d)
        mats = [np.ascontiguousarray(-m.T, dtype=np.float32) for m in (w[:, 0], w[:, 1])]
        mats.append(np.ascontiguousarray(-alpha[:, 0].T, dtype=np.float32))
        bound = self.max_input_norm * float(np.linalg.norm(theta, axis=1).max()) + abs(self.bias)
        clip = bound > 80.0  # exp() of float32 overflows past 88
        wt = np.asarray(weights, dtype=np.float32)
        delta, parent = self.delta, self.parent
        if rows is not None:
            rows = np.asarray(rows, dtype=np.intp)
            delta, parent = delta[rows], parent[rows]
        N = delta.shape[0]
        starts = list(range(0, N, chunk))
        out = np.empty(N)

        def run(part: list[int]) -> None:
            work = _Workspace(chunk, delta.shape[1], wt.shape[0], self.spec.subqueries)
            for s in part:
                sl = slice(s, min(s + chunk, N))
                out[sl] = self._chunk(delta[sl], parent[sl], mats, wt, method, clip, work)

        if threads > 1 and len(starts) > 1:
            parts = [starts[i::threads] for i in range(threads)]
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(run, parts))
        else:
            run(starts)
        return out

    def _chunk(
        self,
        delta: Array,
        parent: Array,
        mats: list[Array],
        wt: Array,
        method: str,
        clip: bool,
        work: _Workspace,
    ) -> Array:
        n, internal, d = delta.shape
        rows = n * internal
        e1, e2, ea, num = (buf[:rows] for buf in work.node)
        np.matmul(delta.reshape(rows, d), mats[0], out=e1)  # −w_1·Δφ
        np.matmul(delta.reshape(rows, d), mats[1], out=e2)  # −w_2·Δφ
        np.matmul(parent.reshape(rows, d), mats[2], out=ea)  # −α·φ
        ea -= self.bias
        for x in (e1, e2, ea):
            if clip:
                np.minimum(x, 80.0, out=x)
            np.exp(x, out=x)
        # P(A) = p σ1 + (1−p) σ2 with p = 1/(1+ea), σ_j = 1/(1+e_j), over one denominator.
        e1 += 1.0
        e2 += 1.0
        np.multiply(ea, e1, out=num)
        num += e2
        ea += 1.0
        ea *= e1
        ea *= e2
        num /= ea
        leaves = _leaf_probabilities(num.reshape(n, internal, -1), work, self.spec.subqueries)
        mean = leaves.reshape(-1, leaves.shape[2]) @ wt  # (n·2^s,)
        mean = mean.reshape(n, -1).astype(float)
        if method == "volume":
            return np.sum(mean * mean, axis=1)
        logs = work.logs[: leaves.shape[0]]
        np.maximum(leaves, 1e-30, out=logs)
        np.log(logs, out=logs)
        logs *= leaves
        per_sample = logs.sum(axis=1)  # −H(P(· | θ_m)) for every sample, (n, M)
        return _entropy(mean) + (per_sample @ wt).astype(float)


class _Workspace:
    """Per-thread float32 buffers for one chunk (no page faults from fresh allocations)."""

    def __init__(self, chunk: int, internal: int, M: int, subqueries: int) -> None:
        self.node = [np.empty((chunk * internal, M), dtype=np.float32) for _ in range(4)]
        leaves = 2**subqueries
        self.leaves = [
            np.empty((chunk, 2**i, M), dtype=np.float32) for i in range(1, 1 + subqueries)
        ]
        self.logs = np.empty((chunk, leaves, M), dtype=np.float32)


def _leaf_probabilities(pA: Array, work: _Workspace, s: int) -> Array:
    """Answer-tuple probabilities (n, 2**s, M) from P(A) at the internal nodes (n, 2**s − 1, M)."""
    n = pA.shape[0]
    reach = None
    for depth in range(s):
        first, count = 2**depth - 1, 2**depth
        p = pA[:, first : first + count]
        nxt = work.leaves[depth][:n]
        left, right = nxt[:, 0::2], nxt[:, 1::2]
        if reach is None:
            left[:] = p
            np.subtract(1.0, p, out=right)
        else:
            np.multiply(reach, p, out=left)
            np.subtract(reach, left, out=right)
        reach = nxt
    return reach


class QuerySelector:
    """Chooses the next query from a fixed database with a given acquisition method."""

    def __init__(
        self,
        features: Array,
        spec: ModelSpec,
        method: str = "information",
        threads: int = 1,
        workers: int = 1,
        screen: Screening | None = None,
        worker_setup: Callable[[], None] | None = None,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"acquisition must be one of {METHODS}, got {method!r}")
        expected = (spec.n_nodes, spec.features)
        if features.ndim != 3 or features.shape[1:] != expected:
            raise ValueError(f"features must be (N, {expected[0]}, {expected[1]})")
        self.features, self.spec, self.method = np.asarray(features, dtype=float), spec, method
        self.threads, self.screen = threads, screen
        fast = spec.modes == 2 and spec.rows_equal and method != "random"
        self.kernel: FusedKernel | ParallelKernel | None = None
        if fast and workers > 1:
            self.kernel = ParallelKernel(self.features, spec, workers, setup=worker_setup)
        elif fast:
            self.kernel = FusedKernel(self.features, spec)

    def close(self) -> None:
        """Release worker processes, if any."""
        if isinstance(self.kernel, ParallelKernel):
            self.kernel.close()

    def scores(
        self,
        theta: Array,
        weights: Array | None = None,
        exact: bool = False,
        rows: Array | None = None,
    ) -> Array:
        """Scores of every query, or of ``rows`` in their order (see
        :func:`scores_from_probabilities`)."""
        weights = _normalised(weights, theta.shape[0])
        if self.kernel is not None and not exact:
            return self.kernel.scores(theta, weights, self.method, threads=self.threads, rows=rows)
        features = self.features if rows is None else self.features[np.asarray(rows, dtype=np.intp)]
        return exact_scores(features, theta, weights, self.spec, self.method)

    def select(
        self,
        theta: Array,
        weights: Array | None = None,
        *,
        exclude: Iterable[int] = (),
        rng: np.random.Generator,
        exact: bool = False,
        screen: Screening | None | str = "default",
    ) -> Selection:
        """Pick the best query not in ``exclude`` (ties and ``random`` broken with ``rng``).

        With a screening (``screen``, by default ``self.screen``; None for none) and fewer
        screening particles than samples, fewer candidates than allowed queries, the selection
        is two-stage, see :class:`Screening`; the screening draws come from ``rng``.
        """
        N = self.features.shape[0]
        excluded = np.zeros(N, dtype=bool)
        excluded[list(exclude)] = True
        if excluded.all():
            raise ValueError("every query in the database has been asked")
        if self.method == "random":
            idx = int(rng.choice(np.flatnonzero(~excluded)))
            return Selection(idx, float("nan"), np.full(N, np.nan))
        M = theta.shape[0]
        screen = self.screen if isinstance(screen, str) else screen
        if screen is not None and screen.particles < M and screen.candidates < (~excluded).sum():
            return self._screened(theta, _normalised(weights, M), excluded, rng, exact, screen)
        scores = self.scores(theta, weights, exact=exact)
        scores[excluded] = np.nan
        return self._best(scores, rng)

    def _best(self, scores: Array, rng: np.random.Generator, screened: int | None = None):
        key = scores if self.method == "volume" else -scores
        best = np.flatnonzero(key == np.nanmin(key))
        idx = int(best[0] if best.size == 1 else rng.choice(best))
        return Selection(idx, float(scores[idx]), scores, screened)

    def _screened(
        self,
        theta: Array,
        weights: Array,
        excluded: Array,
        rng: np.random.Generator,
        exact: bool,
        screen: Screening,
    ) -> Selection:
        draws = theta[systematic_resample(weights, rng, screen.particles)]
        coarse = self.scores(draws, None, exact=exact)
        key = coarse if self.method == "volume" else -coarse
        key[excluded] = np.inf
        top = np.argpartition(key, screen.candidates - 1)[: screen.candidates]
        top.sort()
        scores = np.full(self.features.shape[0], np.nan)
        scores[top] = self.scores(theta, weights, exact=exact, rows=top)
        return self._best(scores, rng, screened=int(top.size))


def _normalised(weights: Array | None, M: int) -> Array:
    if weights is None:
        return np.full(M, 1.0 / M)
    weights = np.asarray(weights, dtype=float)
    return weights / weights.sum()
