"""The prior's support test compiled (numba), the numbers of its numpy form exactly.

``app.core.priors.in_support`` decides ‖w_j‖ ≤ bound, ‖α_j‖ ≤ bound, α_1[0] > … >
α_{k−1}[0] > 0 and |b_j| ≤ bias bound for every particle, a dozen times per SMC update. The
norm is np.linalg.norm's: the square root of the squares added along the row, which numpy
adds in order for rows shorter than 8 (its pairwise summation's base case); :func:`in_support`
does exactly those operations per particle in one compiled pass (the square root and the
comparisons are exact in both), for d < 8. ``tests/core/test_samplers.py`` holds it equal to
the norm-and-order definition.

numba compiles it on first use and caches the machine code beside this file
(``app/core/__pycache__``); ``warm_up`` calls it once.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.core.model import Array

MAX_FEATURES = 7  # numpy sums rows of up to 7 in order; longer rows take the numpy form


@njit(cache=True)
def _in_support(
    theta: Array, k: int, d: int, bound: float, n_bias: int, bias_bound: float
) -> Array:
    M = theta.shape[0]
    out = np.empty(M, dtype=np.bool_)
    blocks = 2 * k - 1
    for m in range(M):
        ok = True
        for b in range(blocks):
            x = theta[m, b * d]
            total = x * x
            for j in range(1, d):
                y = theta[m, b * d + j]
                total = total + y * y
            if not math.sqrt(total) <= bound:
                ok = False
        if k > 1:
            last = theta[m, (2 * k - 2) * d]
            if not last > 0:
                ok = False
            for j in range(k - 2):
                if not theta[m, (k + j + 1) * d] < theta[m, (k + j) * d]:
                    ok = False
        for j in range(n_bias):
            if not abs(theta[m, blocks * d + j]) <= bias_bound:
                ok = False
        out[m] = ok
    return out


def in_support(theta: Array, k: int, d: int, bound: float, n_bias: int, bias_bound: float) -> Array:
    """Boolean (M,): ``app.core.priors.in_support`` of float64 θ (M, P) for d ≤ 7."""
    if d > MAX_FEATURES:
        raise ValueError(f"the compiled support test takes d ≤ {MAX_FEATURES} features, got {d}")
    theta = np.ascontiguousarray(theta, dtype=np.float64)
    if theta.ndim != 2 or theta.shape[1] != (2 * k - 1) * d + n_bias:
        raise ValueError(f"theta must be (M, {(2 * k - 1) * d + n_bias}), got {theta.shape}")
    return _in_support(theta, k, d, float(bound), n_bias, float(bias_bound))


def warm_up() -> None:
    """Compile :func:`in_support` (or load it from numba's cache) before it is needed."""
    in_support(np.zeros((1, 15)), 2, 5, 1.0, 0, 3.0)
