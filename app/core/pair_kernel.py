"""The compiled pair path of the fused kernel: k = 2, rows-equal G (eq. 9), any s and d.

:func:`pair_scores` computes the float32 scores of the paper's case in one compiled pass over
the queries, a block of ``block`` queries at a time and, within a block, one sample at a time
(the innermost loops run over the block's queries, so LLVM vectorises them: 16 float32 lanes
with AVX-512, 8 with AVX2; numba compiles for the host's CPU). For sample m and internal node
n (Δφ_n the difference of the node's options, φ_n its own features, both stored per database as
(nodes, d, N), queries last)::

    e_j = 1 + exp(−w_j·Δφ_n)                     1 / σ_j, eq. 2, j = 1, 2
    e_a = exp(−α·φ_n − b_1 − log G11/G12)        (1 − p) / p, eq. 3 for a rows-equal G
    P(A) = (e_a e_1 + e_2) / ((1 + e_a) e_1 e_2)  = p σ_1 + (1 − p) σ_2, over one denominator
    P(A) ← (1 − ε) P(A) + ε/2                    the lapse rate ε

then the leaves' probabilities down the tree (a node's reach times P(A) for answer A, the rest
for B, heap order) and Σ_leaf P log P; the weighted sums over the samples (Σ_m w_m P(leaf | θ_m)
and Σ_m w_m Σ P log P) accumulate in float64, in the order of m, per query, so a query's score
never depends on which other queries are scored with it or where a block starts. Nothing of
size N × M is written: the block's scratch rows (4 kB each at the default block, some 80 kB
in all) stay in the core's L1 and L2 caches.

``exp`` and ``log`` are Cephes' float32 ones (range reduction by the float's exponent bits and
a polynomial, ~1 ulp, see :func:`_exp` and :func:`_log`), written out here because numba calls
libm's, which does not vectorise; there is no fastmath, so every operation is IEEE float32 in
the order written (``_fma``: a fused multiply-add, rounded once, as the instruction is). The
three exponents are clipped at EXP_LIMIT = 80/3 (their product, the denominator, stays finite
in float32, as in the NumPy path this replaced).
"""

from __future__ import annotations

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from app.core.model import Array

BLOCK = 1024  # queries per block (default): the block's scratch rows stay in cache
_F = np.float32
# Every constant is a float32, so that no float32 expression is promoted to float64.
_ONE, _HALF, _ZERO = _F(1.0), _F(0.5), _F(0.0)
_LOG2E = _F(1.44269504088896341)
_LN2_HI, _LN2_LO = _F(0.693359375), _F(-2.12194440e-4)  # ln 2 = hi + lo, n · hi exact (Cephes)
_SQRTH = _F(0.707106781186547524)
EXP_LIMIT = _F(80.0 / 3)  # the three exponents of a node: their product stays finite in float32
_TINY = _F(1e-30)  # a leaf probability of 0 is taken as this in L log L (which is then 0)
# Cephes expf: e^r on |r| ≤ ln 2 / 2 as 1 + r + r² P(r), relative error ~1 ulp.
_E0, _E1, _E2 = _F(1.9875691500e-4), _F(1.3981999507e-3), _F(8.3334519073e-3)
_E3, _E4, _E5 = _F(4.1665795894e-2), _F(1.6666665459e-1), _F(5.0000001201e-1)
# Cephes logf: log(1 + x) on √½ − 1 ≤ x < √2 − 1 as x − x²/2 + x³ P(x), relative error ~1 ulp.
_L = [_F(c) for c in (7.0376836292e-2, -1.1514610310e-1, 1.1676998740e-1, -1.2420140846e-1,
                       1.4249322787e-1, -1.6668057665e-1, 2.0000714765e-1, -2.4999993993e-1,
                       3.3333331174e-1)]  # fmt: skip
_L0, _L1, _L2, _L3, _L4, _L5, _L6, _L7, _L8 = _L


@intrinsic
def _as_bits(typingctx, x):  # noqa: ANN001, ANN202, ARG001
    """The bits of a float32 as an int32 (an LLVM bitcast, free in vector code)."""
    if x != types.float32:
        return None

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202, ARG001
        return builder.bitcast(args[0], context.get_value_type(types.int32))

    return types.int32(types.float32), codegen


@intrinsic
def _from_bits(typingctx, x):  # noqa: ANN001, ANN202, ARG001
    """The float32 with the low 32 bits of an integer (numba widens int32 arithmetic)."""
    if not isinstance(x, types.Integer):
        return None

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202, ARG001
        i32 = context.get_value_type(types.int32)
        low = args[0] if x.bitwidth == 32 else builder.trunc(args[0], i32)
        return builder.bitcast(low, context.get_value_type(types.float32))

    return types.float32(x), codegen


@intrinsic
def _fma(typingctx, a, b, c):  # noqa: ANN001, ANN202, ARG001
    """a·b + c rounded once (IEEE fused multiply-add, llvm.fma: one instruction, vectorised)."""
    if not (a == b == c and a in (types.float32, types.float64)):
        return None

    def codegen(context, builder, signature, args):  # noqa: ANN001, ANN202, ARG001
        return builder.fma(*args)

    return a(a, a, a), codegen


@njit(cache=True, error_model="numpy", inline="always")
def _exp(x: float) -> float:
    """e^x in float32 for x ≤ EXP_LIMIT (larger taken as that, smaller than −87 as −87):
    x = n ln 2 + r with |r| ≤ ln 2 / 2, e^r by Cephes' polynomial, 2^n from the exponent bits."""
    x = min(max(x, _F(-87.0)), EXP_LIMIT)
    n = np.floor(x * _LOG2E + _HALF)
    r = _fma(n, -_LN2_LO, _fma(n, -_LN2_HI, x))
    p = _fma(_E0, r, _E1)
    p = _fma(p, r, _E2)
    p = _fma(p, r, _E3)
    p = _fma(p, r, _E4)
    p = _fma(p, r, _E5)
    p = _fma(p, r * r, r) + _ONE
    return p * _from_bits((np.int32(n) + 127) << 23)


@njit(cache=True, error_model="numpy", inline="always")
def _log(y: float) -> float:
    """log y in float32 for y ≥ 1e-30 (smaller taken as that): y = 2^e (1 + x) with
    √½ ≤ 1 + x < √2 from the exponent bits, log(1 + x) by Cephes' polynomial."""
    y = max(y, _TINY)
    bits = _as_bits(y)
    e = (bits >> 23) - 126
    m = _from_bits((bits & 0x007FFFFF) | 0x3F000000)  # in [0.5, 1)
    low = m < _SQRTH
    e = e - 1 if low else e
    x = (m + m - _ONE) if low else (m - _ONE)
    z = x * x
    p = _fma(_L0, x, _L1)
    p = _fma(p, x, _L2)
    p = _fma(p, x, _L3)
    p = _fma(p, x, _L4)
    p = _fma(p, x, _L5)
    p = _fma(p, x, _L6)
    p = _fma(p, x, _L7)
    p = _fma(p, x, _L8)
    f = _F(e)
    return _fma(f, _LN2_HI, _fma(-_HALF, z, _fma(x * z, p, f * _LN2_LO)) + x)


@njit(cache=True, error_model="numpy", nogil=True)
def pair_scores(
    delta: Array,
    parent: Array,
    neg_w1: Array,
    neg_w2: Array,
    neg_alpha: Array,
    shift: Array,
    weights: Array,
    lapse: float,
    information: bool,
    out: Array,
    block: int = BLOCK,
) -> None:
    """Scores (float64) of the queries of ``delta``, ``parent`` into ``out`` (N,), ``block``
    queries at a time (the GIL is released).

    delta, parent: (2**s − 1, d, N) float32, the internal nodes in heap order, queries last;
    neg_w1, neg_w2, neg_alpha: (M, d) float32, −w_1, −w_2, −α of every sample; shift: (M,)
    float32, b_1 + log G11/G12 per sample; weights: (M,) float64 summing to 1. ``information``:
    I(answer; θ) in nats, else volume removal Σ_a (Σ_m w P)².
    """
    inner, d, N = delta.shape
    leaves = inner + 1
    M = neg_w1.shape[0]
    B = max(1, min(block, N))
    x1 = np.empty(B, dtype=np.float32)
    x2 = np.empty(B, dtype=np.float32)
    xa = np.empty(B, dtype=np.float32)
    pa = np.empty(B, dtype=np.float32)
    tree = np.empty((inner + leaves, B), dtype=np.float32)  # reach probabilities, heap order
    ent = np.empty(B, dtype=np.float32)
    mean = np.empty((leaves, B))  # Σ_m w_m P(leaf | θ_m)
    neg = np.empty(B)  # Σ_m w_m Σ_leaf P log P
    keep = _F(1.0 - lapse)
    half = _F(0.5 * lapse)
    for q0 in range(0, N, B):
        n = min(B, N - q0)
        mean[:] = 0.0
        neg[:] = 0.0
        tree[0] = _ONE
        for m in range(M):
            wm = weights[m]
            for i in range(inner):
                _linear(delta[i], neg_w1[m], neg_w2[m], q0, n, x1, x2)  # few arrays per loop:
                _linear(parent[i], neg_alpha[m], neg_alpha[m], q0, n, xa, xa)  # LLVM checks
                for q in range(n):  # that they do not overlap, then vectorises
                    xa[q] -= shift[m]
                # P(A) = p σ_1 + (1 − p) σ_2 over one denominator; tree[i] (the reach) times it
                # is the child 2i + 1 (answer A), the rest the child 2i + 2 (answer B).
                for q in range(n):
                    e1 = _ONE + _exp(x1[q])
                    e2 = _ONE + _exp(x2[q])
                    ea = _exp(xa[q])
                    pa[q] = keep * ((ea * e1 + e2) / ((_ONE + ea) * e1 * e2)) + half
                reach, left, right = tree[i], tree[2 * i + 1], tree[2 * i + 2]
                for q in range(n):
                    a = reach[q] * pa[q]
                    left[q] = a
                    right[q] = reach[q] - a
            for leaf in range(leaves):
                row, total = tree[inner + leaf], mean[leaf]
                for q in range(n):
                    total[q] = _fma(wm, np.float64(row[q]), total[q])
                if not information:
                    continue
                if leaf == 0:
                    for q in range(n):
                        ent[q] = row[q] * _log(row[q])
                else:
                    for q in range(n):
                        ent[q] = _fma(row[q], _log(row[q]), ent[q])
            if information:
                for q in range(n):
                    neg[q] = _fma(wm, np.float64(ent[q]), neg[q])
        for q in range(n):
            score = 0.0
            if information:  # H(E_θ P) + E_θ Σ_a P log P
                score = neg[q]
                for leaf in range(leaves):
                    if mean[leaf, q] > 0.0:
                        score -= mean[leaf, q] * np.log(mean[leaf, q])
            else:
                for leaf in range(leaves):
                    score += mean[leaf, q] * mean[leaf, q]
            out[q0 + q] = score


@njit(cache=True, error_model="numpy", inline="always")
def _linear(x: Array, u: Array, v: Array, q0: int, n: int, out: Array, out2: Array) -> None:
    """out[q] = Σ_c x[c, q0 + q] u[c] and out2[q] = Σ_c x[c, q0 + q] v[c] for q < n (fused
    multiply-adds in the order of c, four features per pass; ``out2`` may be ``out`` when ``v``
    is ``u``). Rows are taken as views: an index q0 + q would be checked for wrap-around,
    which does not vectorise."""
    d = x.shape[0]
    c = 0
    while c < d:
        r0 = x[c, q0 : q0 + n]
        if c + 4 <= d:
            r1, r2, r3 = x[c + 1, q0 : q0 + n], x[c + 2, q0 : q0 + n], x[c + 3, q0 : q0 + n]
            u0, u1, u2, u3 = u[c], u[c + 1], u[c + 2], u[c + 3]
            v0, v1, v2, v3 = v[c], v[c + 1], v[c + 2], v[c + 3]
            for q in range(n):
                a0, a1, a2, a3 = r0[q], r1[q], r2[q], r3[q]
                y, z = (_ZERO, _ZERO) if c == 0 else (out[q], out2[q])
                out[q] = _fma(a3, u3, _fma(a2, u2, _fma(a1, u1, _fma(a0, u0, y))))
                out2[q] = _fma(a3, v3, _fma(a2, v2, _fma(a1, v1, _fma(a0, v0, z))))
            c += 4
        else:
            u0, v0 = u[c], v[c]
            for q in range(n):
                y, z = (_ZERO, _ZERO) if c == 0 else (out[q], out2[q])
                out[q] = _fma(r0[q], u0, y)
                out2[q] = _fma(r0[q], v0, z)
            c += 1


def warm_up() -> None:
    """Compile :func:`pair_scores` (or load it from numba's cache beside this file) for the
    argument types :class:`app.core.kernel.FusedKernel` passes, so that no selection pays it
    (``scripts/warm_numba.py`` calls it; a server process compiles or loads it when it scores
    the shared prior at start-up, ``LearningRuntime.warm_up``)."""
    f32 = np.zeros((3, 5, 4), dtype=np.float32)
    u = np.zeros((2, 5), dtype=np.float32)
    shift = np.zeros(2, dtype=np.float32)
    pair_scores(f32, f32, u, u, u, shift, np.full(2, 0.5), 0.0, True, np.empty(4), BLOCK)
