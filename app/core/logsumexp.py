"""``scipy.special.logsumexp`` of real arrays, its numbers bit for bit, without its overhead.

The SMC's evidence bookkeeping calls logsumexp on a few thousand numbers several times per
update; scipy's array-API layer costs some 0.1-0.3 ms per call around a few microseconds of
arithmetic. :func:`logsumexp` repeats scipy's own steps (scipy ≥ 1.15, no ``b``, real
input): the largest element a_max of each slice is taken out of the sum (all of its copies,
m of them), s = Σ exp(a − a_max) over the rest divided by m, and log p = log1p(s) + log m +
a_max; where that is not finite, log Σ exp(a) directly. At import it is checked against
scipy's on a fixed set of arrays (ties, −inf, +inf and NaN included); should another scipy
compute differently, :data:`EXACT` is False and scipy's function is used instead, so the
numbers are always scipy's.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp as _scipy_logsumexp

from app.core.model import Array


def _replica(a: Array, axis: int | None = None) -> Array | float:
    a = np.atleast_1d(np.asarray(a, dtype=float))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        a_max = np.max(a, axis=axis, keepdims=True)
        top = a == a_max
        m = np.sum(top.astype(float), axis=axis, keepdims=True)
        s = np.sum(np.exp(np.where(top, -np.inf, a) - a_max), axis=axis, keepdims=True)
        s = np.where(s == 0, s, s / m)
        # scipy's sign handling does nothing here: s ≥ 0 (or NaN) and m ≥ 0 for real a
        out = np.log1p(s) + np.log(m) + a_max
        finite = np.isfinite(out)
        if not np.all(finite):
            direct = np.log(np.sum(np.exp(a), axis=axis, keepdims=True))
            out = np.where(finite, out, direct)
    out = np.squeeze(out, axis=tuple(range(a.ndim)) if axis is None else axis)
    return out[()] if out.ndim == 0 else out


def _agrees() -> bool:
    """The replica gives scipy's numbers on arrays of every kind the SMC can pass."""
    rng = np.random.default_rng(31)
    cases: list[tuple[Array, int | None]] = []
    for shape, axis in (((1000,), None), ((4, 250), 1), ((7, 3), 1), ((3, 5), 0), ((1,), None)):
        for scale in (1e-3, 1.0, 30.0, 700.0):
            cases.append((scale * rng.standard_normal(shape), axis))
    tied = np.round(rng.standard_normal((4, 250)), 1)
    tied[0, :] = 2.0
    cases.append((tied, 1))
    special = rng.standard_normal((6, 8))
    special[0], special[1, :3], special[2, 0], special[3, 1] = -np.inf, -np.inf, np.inf, np.nan
    special[4, :2] = np.inf
    cases += [(special, 1), (special, None), (np.full(5, -np.inf), None)]
    for a, axis in cases:
        mine = np.asarray(_replica(a, axis=axis))
        theirs = np.asarray(_scipy_logsumexp(a, axis=axis))
        if mine.shape != theirs.shape or mine.tobytes() != theirs.tobytes():
            return False
    return True


EXACT = _agrees()  # the replica is scipy's here (else scipy's own function is used)


def logsumexp(a: Array, axis: int | None = None) -> Array | float:
    """``scipy.special.logsumexp(a, axis=axis)`` of a real array, the same numbers."""
    if EXACT:
        return _replica(a, axis=axis)
    return _scipy_logsumexp(a, axis=axis)
