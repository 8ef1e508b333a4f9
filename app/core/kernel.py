"""Scoring kernels for query selection: the exact float64 path and the fused float32 kernel.

Both compute acquisition scores (N,) of hierarchical queries from M weighted posterior samples:
volume removal (eq. 11, Σ_a (Σ_m w_m P(a | θ_m, q))², smaller is better) and information gain
(I(a; θ) in nats, larger is better). The exact path runs the float64 forward recursion of
:func:`app.core.model.answer_probabilities` (eq. 6); it is the oracle the tests hold the fused
kernel to.

:class:`FusedKernel` computes the same scores in float32 for any k, s and row-stochastic G:

* **pair** (k = 2, rows-equal G with positive entries, the paper's case, eq. 9): per internal
  node P(A) = p σ_1 + (1 − p) σ_2 over one denominator, then the leaf products, by one
  compiled (numba) pass over the queries that keeps every intermediate in cache
  (:mod:`app.core.pair_kernel`, which documents it; sums over the samples in float64);
* **forward** (anything else): the forward recursion of eq. 6 down the query tree, a chunk of
  queries at a time in preallocated NumPy buffers, one level of the tree per step, every
  level's messages extending their parent's (no per-leaf rework).

The forward step for the 2^i internal nodes n at depth i (φ_n the node's trajectory, the one
chosen before its sub-query; Δφ_n = φ_{2n+1} − φ_{2n+2}), all samples m and modes j at once::

    u_j  = exp(α_j·φ_n + b_j)       (u_k = 1: β_k = 0, b_k = 0)          k − 1 products
    Z    = G u                       Z_{j0} = Σ_j1 G[j0,j1] u_j1          eq. 3 denominators
    g    = u ⊙ (Gᵀ (f / Z))          g_j1 = Σ_j0 f_j0 T(j0 → j1)          eq. 3 and eq. 6
    c_j  = 1 + exp(−w_j·Δφ_n)        1 / σ(w_j·Δφ_n)                      k products, eq. 2
    f_{2n+1} = g / c,  f_{2n+2} = g − f_{2n+1}                            the children

with f = π (``ModelSpec.initial``) at the root and b_j the mode-utility biases
(``ModelSpec.mode_bias``; without them b_j = 0 and the addition is skipped); at the last level
the children's messages are summed over modes into P(answer tuple). G enters as H (each row
divided by its largest entry, which cancels in f / Z), applied elementwise over its nonzero
entries, so band rows are plain sums; for a rows-equal G the step collapses to
g = H_0 ⊙ u · (Σ_j f_j) / Z (one Z), and for G = I (and k = 1) the transitions are the identity
and skipped.

Exactness in float32 (exp overflows past 88): σ's exponent is clipped at 80 only when it could
pass it (the pair path clips its three exponents at 80/3, as its denominator multiplies them);
the transition exponents |α_j·φ + b_j| are bounded by ‖α_j‖‖φ‖ + |b_j|, and while that bound
is ≤ 80 every Z lies in [e^−80/k, k e^80], so nothing over- or underflows. Queries beyond it
(parent nodes of large ‖φ‖, e.g. 33 of the driving database's 10 000 with ‖α_j‖ ≤ 5) take the
exact path, the others stay on the fused one. The pair path subtracts b_1 + log G11/G12 per
sample (without mode biases the constant log G11/G12 for every sample).

The lapse rate ε (``ModelSpec.lapse``) mixes each sub-query's P(A) as (1 − ε)·P(A) + ε/2: in
the pair path on the node's marginal P(A) (Σ_j T_j = 1, so that is the same), in the forward
path on every mode's σ_j (f_{2n+1} = g ⊙ ((1 − ε)/c + ε/2)); ε = 0 skips it. Models with the
weak answer ("about the same", 4**s answer tuples) are scored, for a rows-equal G, by a
third float32 path (the factorised form, eq. 9, over the 4 answer codes A, B, same→A,
same→B of every sub-query: P(code | node) = Σ_j T_j P(code | j) by matrix products and
``expit``, then the products along the 4**s paths); for any other G by the exact path.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.special import expit

from app.core.model import (
    Array,
    ModelSpec,
    answer_probabilities,
    mode_biases,
    unpack,
    weak_leaf_probabilities,
)
from app.core.pair_kernel import BLOCK, pair_scores

SCORED = ("volume", "information")
EXP_LIMIT = 80.0  # float32 exp overflows past 88.7
# float32 entries per chunk buffer (modes × nodes × samples): 32 queries of the paper's case at
# M = 1000, as before. Larger chunks make the (nodes × d)·(d × M) products big enough for
# OpenBLAS to thread them, which on shared cores was measured 2-5× slower.
CHUNK_ELEMENTS = 96_000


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
    """Scores (N,) by the exact float64 forward recursion (eq. 6), chunked over queries.

    features: (N, 2**(s+1) − 1, d); theta: (M, (2k − 1)d); weights: (M,), summing to 1.
    The answer tuples are those of :func:`~app.core.model.answer_probabilities` (with the
    weak answer: 4**s, the lapse included).
    """
    N = features.shape[0]
    out = np.empty(N)
    for start in range(0, N, chunk):
        sl = slice(start, min(start + chunk, N))
        P = answer_probabilities(features[sl], theta, spec, chunk=chunk)
        out[sl] = scores_from_probabilities(P, weights, method)
    return out


@dataclass
class _Params:
    """One call's samples as float32 matrices (d, M), and whether exponents need clipping."""

    neg_w: list[Array]  # −w_j (d, M) for every mode (forward) or [−w_1, −w_2, −α] (M, d) (pair)
    alpha: list[Array]  # α_j, j < k (forward only)
    weights: Array  # (M,) float32 (forward) or float64 (pair: its sums are float64)
    clip: bool
    bias: list[Array] | None = None  # mode biases (M,) float32: b_j, j < k (forward) or
    # [b_1 + log G11/G12] (pair, always); None without ``ModelSpec.mode_bias`` (forward)


class FusedKernel:
    """Float32 scores for any k, s and row-stochastic G, fused per chunk of queries.

    Per database it precomputes, for every internal node n of every query, the difference
    Δφ_n between the node's two options and the node's own features φ_n (the trajectory the
    mode transition before its sub-query depends on, eq. 3), level by level of the tree. A
    selection then costs, per chunk, (2k − 1) small matrix products per level and a few
    in-place passes over preallocated per-thread buffers (see the module docstring for the
    recursion). Chunks can be shared between threads; :class:`app.core.parallel.ParallelKernel`
    shards the database over processes instead, which scales better.
    """

    def __init__(self, features: Array, spec: ModelSpec) -> None:
        """features: (N, 2**(s+1) − 1, d) in heap order (kept by reference for the exact
        fallback)."""
        self.spec = spec
        self.features = np.asarray(features)
        f = np.asarray(features, dtype=np.float32)
        s, k = spec.subqueries, spec.modes
        levels = [np.arange(2**i - 1, 2 ** (i + 1) - 1) for i in range(s)]
        self.delta = [np.ascontiguousarray(f[:, 2 * n + 1] - f[:, 2 * n + 2]) for n in levels]
        self.parent = [np.ascontiguousarray(f[:, n]) for n in levels]
        self.pair = k == 2 and spec.rows_equal and bool(np.all(spec.G[0] > 0))
        if self.pair:  # heap order of all internal nodes, (N, 2**s − 1, d)
            self.delta = [np.concatenate(self.delta, axis=1)]
            self.parent = [np.concatenate(self.parent, axis=1)]
            self.bias = float(np.log(spec.G[0, 0] / spec.G[0, 1]))
            # The compiled pair path reads them as (2**s − 1, d, N): queries last.
            self.delta_t, self.parent_t = (np.ascontiguousarray(x[0].transpose(1, 2, 0))
                                           for x in (self.delta, self.parent))  # fmt: skip
        self.moving = k > 1 and not np.allclose(spec.G, np.eye(k))  # G = I: no transitions
        # The transitions use H = G with every row divided by its largest entry: a row's scale
        # cancels in f_j0 / Z_j0, and rows whose nonzero entries are equal (band) become sums.
        # Nonzero entries of H for Z = H u (u_k ≡ 1, written as index −1) and of Hᵀ for g.
        H = spec.G / spec.G.max(axis=1, keepdims=True)
        self.z_terms = [
            [(b if b < k - 1 else -1, float(H[a, b])) for b in range(k) if H[a, b] > 0]
            for a in range(k)
        ]
        self.g_terms = [[(a, float(H[a, b])) for a in range(k) if H[a, b] > 0] for b in range(k)]
        self.collapse = spec.rows_equal  # one Z for all j0: g_j = H_0j u_j Σ_j0 f_j0 / Z
        self.row = [float(x) for x in H[0]]
        self.initial = spec.initial.astype(np.float32)[:, None, None]
        self.max_delta = max(float(np.linalg.norm(x, axis=-1).max(initial=0)) for x in self.delta)
        # Largest ‖φ‖ of each query's parent nodes (N,), and over the database.
        self.parent_norm = np.max([np.linalg.norm(x, axis=-1).max(axis=1) for x in self.parent], 0)
        self.max_parent = float(self.parent_norm.max(initial=0))

    @property
    def path(self) -> str:
        """Which fused path this kernel runs: "pair" (eq. 9) or "forward" (eq. 6)."""
        return "pair" if self.pair else "forward"

    def scores(
        self,
        theta: Array,
        weights: Array,
        method: str,
        chunk: int | None = None,
        threads: int = 1,
        rows: Array | None = None,
    ) -> Array:
        """Scores (N,) as in :func:`scores_from_probabilities`, in float32 internally.

        theta: (M, (2k − 1)d); weights: (M,) summing to 1. ``rows``: score only these queries
        (in this order); ``chunk``: queries per pass (default: buffers of about 96 000 floats).
        """
        if method not in SCORED:
            raise ValueError(f"unknown scored method {method!r}")
        theta = np.asarray(theta, dtype=float)
        if self.spec.weak:  # 4**s answer tuples (see the module docstring)
            if not self.spec.rows_equal:
                feats = self.features if rows is None else self.features[np.asarray(rows, np.intp)]
                return exact_scores(feats, theta, np.asarray(weights, float), self.spec, method)
            return self._weak_scores(theta, np.asarray(weights, float), method, chunk, rows)
        prm = self._params(theta, weights)
        if prm is None:  # transition exponents could overflow float32 on some queries
            return self._split_scores(theta, weights, method, chunk, threads, rows)
        return self._fused(theta, prm, method, chunk, threads, rows)

    def _fused(
        self,
        theta: Array,
        prm: _Params,
        method: str,
        chunk: int | None,
        threads: int,
        rows: Array | None,
    ) -> Array:
        """The fused float32 scores of ``rows`` (None: every query) with parameters ``prm``."""
        if self.pair:
            return self._pair_scores(prm, method, chunk, threads, rows)
        delta, parent = self.delta, self.parent
        if rows is not None:
            rows = np.asarray(rows, dtype=np.intp)
            delta, parent = [x[rows] for x in delta], [x[rows] for x in parent]
        N, M = delta[0].shape[0], theta.shape[0]
        chunk = chunk or self._default_chunk(M)
        starts = list(range(0, N, chunk))
        out = np.empty(N)

        def run(part: list[int]) -> None:
            work = self._workspace(chunk, M)
            for s in part:
                sl = slice(s, min(s + chunk, N))
                d, p = [x[sl] for x in delta], [x[sl] for x in parent]
                leaves = self._forward_leaves(d, p, prm, work)
                out[sl] = _leaf_scores(leaves, prm.weights, method, work.logs)

        if threads > 1 and len(starts) > 1:
            parts = [starts[i::threads] for i in range(threads)]
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(run, parts))
        else:
            run(starts)
        return out

    def _pair_scores(
        self, prm: _Params, method: str, chunk: int | None, threads: int, rows: Array | None
    ) -> Array:
        """The compiled pair path (:mod:`app.core.pair_kernel`) on ``rows`` (None: every
        query), ``chunk`` queries per block, split into ``threads`` parts (it drops the GIL)."""
        delta, parent = self.delta_t, self.parent_t
        if rows is not None:
            rows = np.asarray(rows, dtype=np.intp)
            delta, parent = (np.ascontiguousarray(x[:, :, rows]) for x in (delta, parent))
        N = delta.shape[2]
        out = np.empty(N)
        block = chunk or BLOCK
        w1, w2, alpha = prm.neg_w
        args = (w1, w2, alpha, prm.bias[0], prm.weights, float(self.spec.lapse))
        info = method == "information"
        edges = np.linspace(0, N, max(1, min(threads, N // block)) + 1).astype(int)
        parts = [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]

        def run(part: tuple[int, int]) -> None:
            a, b = part
            d, p = (np.ascontiguousarray(x[:, :, a:b]) for x in (delta, parent))
            pair_scores(d, p, *args, info, out[a:b], block)

        if len(parts) > 1:
            with ThreadPoolExecutor(len(parts)) as pool:
                list(pool.map(run, parts))
        elif parts:
            pair_scores(delta, parent, *args, info, out, block)
        return out

    def _split_scores(
        self,
        theta: Array,
        weights: Array,
        method: str,
        chunk: int | None,
        threads: int,
        rows: Array | None,
    ) -> Array:
        """Scores when the transition bound ‖α_j‖‖φ‖ + |b_j| passes ``EXP_LIMIT`` on some
        queries: those (whose parent nodes have large ‖φ‖) take the exact path, the others
        the fused one (a query's score does not depend on which others are scored with it)."""
        rows = np.arange(len(self.parent_norm)) if rows is None else np.asarray(rows, np.intp)
        _, alpha = unpack(theta, self.spec.modes, self.spec.features)
        c = mode_biases(theta, self.spec)
        top = 0.0 if c is None else float(np.abs(c).max(initial=0.0))
        safe = self.parent_norm[rows] * _max_norm(alpha) + top <= EXP_LIMIT
        out = np.empty(len(rows))
        if np.any(~safe):
            feats = self.features[rows[~safe]]
            out[~safe] = exact_scores(feats, theta, np.asarray(weights, float), self.spec, method)
        if np.any(safe):
            prm = self._params(theta, weights, float(self.parent_norm[rows[safe]].max()))
            out[safe] = self._fused(theta, prm, method, chunk, threads, rows[safe])
        return out

    def _weak_scores(
        self, theta: Array, weights: Array, method: str, chunk: int | None, rows: Array | None
    ) -> Array:
        """Float32 scores of a rows-equal-G model with the weak answer (the factorised form,
        eq. 9 over the 4 answer codes of every sub-query; any k)."""
        spec, k, d = self.spec, self.spec.modes, self.spec.features
        f = self.features if rows is None else self.features[np.asarray(rows, np.intp)]
        f = np.asarray(f, dtype=np.float32)
        inner = 2**spec.subqueries - 1
        delta = f[:, 1 : 2 * inner : 2] - f[:, 2 : 2 * inner + 1 : 2]  # (N, I, d)
        parent = f[:, :inner]
        w, alpha = unpack(theta, k, d)
        ws = [np.ascontiguousarray(w[:, j].T, dtype=np.float32) for j in range(k)]
        al = [np.ascontiguousarray(alpha[:, j].T, dtype=np.float32) for j in range(k - 1)]
        c = mode_biases(theta, spec)
        with np.errstate(divide="ignore"):
            logg = np.log(spec.G[0])
        shift = [logg[j] + (0.0 if c is None else c[:, j]) for j in range(k)]
        shift = [np.asarray(x, dtype=np.float32) for x in shift]
        N, M = f.shape[0], theta.shape[0]
        chunk = chunk or int(np.clip(CHUNK_ELEMENTS // (inner * M * 4), 8, 4096))
        wt = np.asarray(weights, dtype=np.float32)
        out = np.empty(N)
        for start in range(0, N, chunk):
            sl = slice(start, min(start + chunk, N))
            n = f[sl].shape[0]
            D, P = delta[sl].reshape(-1, d), parent[sl].reshape(-1, d)
            u = [P @ al[j] + shift[j] for j in range(k - 1)] + [
                np.broadcast_to(shift[-1], (n * inner, M))
            ]
            top = np.maximum.reduce(u)
            T = [np.exp(x - top) for x in u]
            z = sum(T)
            pA, pS = np.zeros_like(top), np.zeros_like(top)
            for j in range(k):
                x = D @ ws[j]
                T[j] /= z
                pA += T[j] * expit(x - self.spec.weak_threshold)
                pS += (
                    T[j] * expit(self.spec.weak_threshold - x) * expit(self.spec.weak_threshold + x)
                )
            pS *= np.float32(-np.expm1(-2.0 * self.spec.weak_threshold))
            if spec.lapse:
                pA, pS = ((1.0 - spec.lapse) * p + spec.lapse / 3.0 for p in (pA, pS))
            node = np.stack([pA, 1.0 - pA - pS, 0.5 * pS, 0.5 * pS], axis=-1)  # (n·I, M, 4)
            node = node.reshape(n, inner, M, 4).transpose(0, 2, 1, 3)
            leaves = np.ascontiguousarray(weak_leaf_probabilities(node).transpose(0, 2, 1))
            np.maximum(leaves, 0.0, out=leaves)
            out[sl] = _leaf_scores(leaves, wt, method, np.empty_like(leaves))
        return out

    def _default_chunk(self, M: int) -> int:
        s, k = self.spec.subqueries, self.spec.modes
        per_query = k * 2 ** (s - 1) * M  # the forward path's widest level
        return int(np.clip(CHUNK_ELEMENTS // per_query, 8, 4096))

    def _params(
        self, theta: Array, weights: Array, max_parent: float | None = None
    ) -> _Params | None:
        """The kernel's float32 parameters, or None when a transition exponent could pass
        ``EXP_LIMIT`` on a query whose parent ‖φ‖ is up to ``max_parent`` (default: the
        database's largest)."""
        max_parent = self.max_parent if max_parent is None else max_parent
        k, d = self.spec.modes, self.spec.features
        w, alpha = unpack(theta, k, d)
        as32 = lambda m: np.ascontiguousarray(m.T, dtype=np.float32)  # noqa: E731
        wt = np.asarray(weights, dtype=np.float32)
        c = mode_biases(theta, self.spec)  # (M, k) or None
        top = 0.0 if c is None else float(np.abs(c).max(initial=0.0))  # largest |b_j|
        if self.pair:  # (M, d) rows, and b_1 + log G11/G12 per sample (the exponents are
            # always clipped at EXP_LIMIT / 3 there, which changes nothing below it)
            mats = [np.ascontiguousarray(x, dtype=np.float32) for x in (-w[:, 0], -w[:, 1])]
            mats.append(np.ascontiguousarray(-alpha[:, 0], dtype=np.float32))
            shift = np.full(theta.shape[0], self.bias) if c is None else c[:, 0] + self.bias
            weights64 = np.ascontiguousarray(weights, dtype=float)
            return _Params(mats, [], weights64, True, [np.asarray(shift, dtype=np.float32)])
        if self.moving and max_parent * _max_norm(alpha) + top > EXP_LIMIT:
            return None
        neg_w = [as32(-w[:, j]) for j in range(k)]
        alphas = [as32(alpha[:, j]) for j in range(k - 1)]
        bias = None if c is None else [np.asarray(c[:, j], dtype=np.float32) for j in range(k - 1)]
        return _Params(neg_w, alphas, wt, _clip(self, w), bias)

    def _workspace(self, chunk: int, M: int) -> _Workspace:
        return _Workspace(chunk, M, self.spec.subqueries, self.spec.modes)

    def _forward_leaves(
        self, delta: list[Array], parent: list[Array], prm: _Params, work: _Workspace
    ) -> Array:
        """Leaf probabilities (n, 2**s, M) by the forward recursion of eq. 6 (any k, G).

        delta[i], parent[i]: (n, 2**i, d) for the internal nodes at depth i, in heap order.
        """
        s, k = self.spec.subqueries, self.spec.modes
        n, d, M = delta[0].shape[0], self.spec.features, work.M
        f: Array = self.initial  # (k, 1, 1): the mode law during q0, eq. 4
        for depth in range(s):
            c = 2**depth
            rows = n * c
            g = self._transition(f, parent[depth].reshape(rows, d), prm, work) if self.moving else f
            inv = work.view("E", k, rows)  # 1 + exp(−w_j·Δφ) = 1/σ_j, (k, rows, M)
            dl = delta[depth].reshape(rows, d)
            for j in range(k):
                np.matmul(dl, prm.neg_w[j], out=inv[j])
            if prm.clip:
                np.minimum(inv, EXP_LIMIT, out=inv)
            np.exp(inv, out=inv)
            inv += 1.0
            g4 = np.broadcast_to(g, (k, rows, M)).reshape(k, n, c, M)
            last = depth == s - 1
            nxt = work.view("B" if last else "F" + "ab"[depth % 2], k, 2 * rows)
            kids = nxt.reshape(k, n, c, 2, M)
            if self.spec.lapse:  # P(A | j) = (1 − ε) σ_j + ε/2
                np.divide(np.float32(1.0 - self.spec.lapse), inv, out=inv)
                inv += np.float32(0.5 * self.spec.lapse)
                np.multiply(g4, inv.reshape(k, n, c, M), out=kids[:, :, :, 0])
            else:
                np.divide(g4, inv.reshape(k, n, c, M), out=kids[:, :, :, 0])  # option A
            np.subtract(g4, kids[:, :, :, 0], out=kids[:, :, :, 1])  # option B
            f = nxt
        leaves = work.leaves[-1][:n]
        np.sum(f.reshape(k, n, 2**s, M), axis=0, out=leaves)
        return leaves

    def _transition(self, f: Array, phi: Array, prm: _Params, work: _Workspace) -> Array:
        """g (k, rows, M): messages f (k, rows, M) or (k, 1, 1) moved over one mode
        transition after the trajectories phi (rows, d), eq. 3."""
        k, rows = self.spec.modes, phi.shape[0]
        u = work.view("U", k, rows)  # u_k = 1 was set when the workspace was made
        for j in range(k - 1):
            np.matmul(phi, prm.alpha[j], out=u[j])
            if prm.bias is not None:
                u[j] += prm.bias[j]  # α_j·φ + b_j, b_j per sample (columns)
        np.exp(u[: k - 1], out=u[: k - 1])
        z, g, tmp = work.view("Z", k, rows), work.view("G", k, rows), work.view("T", 1, rows)[0]
        if self.collapse:
            return self._collapsed(f, u, z, g, tmp)
        _mix(self.z_terms, u, z, tmp)  # Z = H u
        np.divide(f, z, out=z)  # f_j0 / Z_j0
        _mix(self.g_terms, z, g, tmp)  # Hᵀ (f / Z)
        g[: k - 1] *= u[: k - 1]
        return g

    def _collapsed(self, f: Array, u: Array, z: Array, g: Array, tmp: Array) -> Array:
        """The transition for a rows-equal G: Z is the same for every previous mode, so
        g_j = H_0j u_j q with q = Σ_j0 f_j0 / Z (the mode forgets the previous one, eq. 9)."""
        k = self.spec.modes
        q = z[0]
        _mix(self.z_terms[:1], u, z[:1], tmp)
        if f is self.initial:  # π sums to 1
            np.divide(1.0, q, out=q)
        else:
            np.sum(f, axis=0, out=z[1])
            np.divide(z[1], q, out=q)
        for j, c in enumerate(self.row):
            if c == 0.0:
                g[j].fill(0.0)
                continue
            if j < k - 1:
                np.multiply(u[j], q, out=g[j])
            else:
                np.copyto(g[j], q)
            if c != 1.0:
                g[j] *= c
        return g


def _mix(terms: list[list[tuple[int, float]]], x: Array, out: Array, tmp: Array) -> None:
    """out[a] = Σ_(b, c) in terms[a] of c·x[b] for (k, rows, M) arrays, b = -1 meaning 1.

    Elementwise rather than one k×k matrix product: faster for small k, never BLAS-threaded,
    and every entry's result independent of the chunk it is in.
    """
    for a, row in enumerate(terms):
        dst, const = out[a], sum(c for b, c in row if b < 0)
        items = sorted(((b, c) for b, c in row if b >= 0), key=lambda t: t[1] != 1.0)
        if not items:
            dst.fill(const)
            continue
        (b0, c0), rest = items[0], items[1:]
        if c0 != 1.0:
            np.multiply(x[b0], c0, out=dst)
        elif rest and rest[0][1] == 1.0:  # coefficients of 1 (H's band rows): plain sums
            np.add(x[b0], x[rest[0][0]], out=dst)
            rest = rest[1:]
        elif const:
            np.add(x[b0], const, out=dst)
            const = 0.0
        else:
            np.copyto(dst, x[b0])
        for b, c in rest:
            if c == 1.0:
                dst += x[b]
            else:
                np.multiply(x[b], c, out=tmp)
                dst += tmp
        if const:
            dst += const


def _max_norm(blocks: Array) -> float:
    """Largest ‖x‖ over samples and blocks of (M, b, d)."""
    return float(np.linalg.norm(blocks, axis=-1).max(initial=0.0))


def _clip(kernel: FusedKernel, w: Array) -> bool:
    return kernel.max_delta * _max_norm(w) > EXP_LIMIT


class _Workspace:
    """Per-thread float32 buffers for one chunk of ``chunk`` queries and M samples (no page
    faults from fresh allocations). Forward buffers hold (k, chunk·2**(s−1), M) at most; a
    ``view`` of fewer rows is a contiguous leading part of the buffer."""

    def __init__(self, chunk: int, M: int, s: int, k: int) -> None:
        self.M = M
        widest = chunk * 2 ** (s - 1)
        names = ("E", "U", "Z", "G", "Fa", "Fb")
        self.buffers = {x: np.empty(k * widest * M, dtype=np.float32) for x in names}
        self.buffers["T"] = np.empty(widest * M, dtype=np.float32)
        self.buffers["B"] = np.empty(k * 2 * widest * M, dtype=np.float32)
        self.buffers["U"].reshape(k, widest, M)[k - 1] = 1.0  # β_k = 0
        self.widest = widest
        self.leaves = [np.empty((chunk, 2**i, M), dtype=np.float32) for i in range(1, 1 + s)]
        self.logs = np.empty((chunk, 2**s, M), dtype=np.float32)

    def view(self, name: str, k: int, rows: int) -> Array:
        """Buffer ``name`` as (k, rows, M), rows ≤ its width; "U" keeps its stride so that its
        last mode stays the ones it was filled with."""
        buf = self.buffers[name]
        if name == "U":
            return buf.reshape(k, self.widest, self.M)[:, :rows]
        return buf[: k * rows * self.M].reshape(k, rows, self.M)


def _leaf_scores(leaves: Array, wt: Array, method: str, logs: Array) -> Array:
    """Scores (n,) from leaf probabilities (n, 2**s, M) and float32 weights (M,)."""
    n = leaves.shape[0]
    # einsum, not BLAS gemv: gemv sums a chunk's last rows in another order, which would make
    # a query's score depend on where the chunk (or a worker's shard) boundaries fall.
    mean = np.einsum("tm,m->t", leaves.reshape(-1, leaves.shape[2]), wt)  # (n·2^s,)
    mean = mean.reshape(n, -1).astype(float)
    if method == "volume":
        return np.sum(mean * mean, axis=1)
    logs = logs[:n]
    np.maximum(leaves, 1e-30, out=logs)
    np.log(logs, out=logs)
    logs *= leaves
    per_sample = logs.sum(axis=1)  # −H(P(· | θ_m)) for every sample, (n, M)
    return _entropy(mean) + np.einsum("nm,m->n", per_sample, wt).astype(float)
