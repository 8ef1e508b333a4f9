"""The SMC's random-walk proposals, compiled (numba), equal bit for bit to the numpy form.

``SequentialMonteCarlo`` proposes θ' = θ + scale · L_p z for every particle of population p
(L_p the Cholesky factor of its covariance, z standard normal). Until issue 31 this was
``particles + scale * np.einsum("pij,psj->psi", chol, z).reshape(-1, P)``; at M = 1000 the
einsum alone took a third of a move step. :func:`random_walk` computes the same numbers in one
compiled pass: every L_p z is summed in the order numpy's einsum kernel sums it (its SIMD
dot product of two contiguous float64 vectors at the baseline's two lanes, mul and add
unfused: lane 0 takes the even terms, lane 1 the odd ones, eight terms per round added last
to first, then the rest two at a time, the lanes added at the end), so the proposals, and
every draw after them, are those of the stored sessions (``tests/core/test_samplers.py``
compares it with the einsum on every parameter count up to 40).

numba compiles it on first use and caches the machine code beside this file
(``app/core/__pycache__``); ``warm_up`` calls it once.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from app.core.model import Array


@njit(cache=True)
def _add_terms(acc: Array, c: float, zt: Array, j: int) -> None:
    """acc[s] = c·z[s, j] + acc[s] for every particle s of the population (zt: z transposed)."""
    for s in range(acc.size):
        acc[s] = c * zt[j, s] + acc[s]


@njit(cache=True)
def _random_walk(particles: Array, chol: Array, z: Array, scale: float) -> Array:
    """For every population p and row i, L_p[i]·z of all its particles at once, in the order
    of numpy's einsum kernel (see the module docstring): acc0 the even lane, acc1 the odd."""
    pops, size, P = z.shape
    out = np.empty((pops * size, P))
    acc0, acc1 = np.empty(size), np.empty(size)
    for p in range(pops):
        zt = np.ascontiguousarray(z[p].T)
        for i in range(P):
            acc0[:] = 0.0
            acc1[:] = 0.0
            j, n = 0, P
            while n >= 8:
                for t in (6, 4, 2, 0):
                    _add_terms(acc0, chol[p, i, j + t], zt, j + t)
                    _add_terms(acc1, chol[p, i, j + t + 1], zt, j + t + 1)
                j += 8
                n -= 8
            while n > 0:
                _add_terms(acc0, chol[p, i, j], zt, j)
                if n >= 2:
                    _add_terms(acc1, chol[p, i, j + 1], zt, j + 1)
                else:
                    for s in range(size):
                        acc1[s] = 0.0 + acc1[s]
                j += 2
                n -= 2
            for s in range(size):
                out[p * size + s, i] = particles[p * size + s, i] + scale * (
                    0.0 + (acc0[s] + acc1[s])
                )
    return out


def random_walk(particles: Array, chol: Array, z: Array, scale: float) -> Array:
    """Proposals ``particles + scale * einsum("pij,psj->psi", chol, z).reshape(-1, P)``,
    bit for bit: particles (pops·size, P), chol (pops, P, P), z (pops, size, P)."""
    pops, size, P = z.shape
    if particles.shape != (pops * size, P) or chol.shape != (pops, P, P):
        raise ValueError(
            f"random_walk needs particles ({pops * size}, {P}) and chol ({pops}, {P}, {P}); "
            f"got {particles.shape} and {chol.shape}"
        )
    return _random_walk(
        np.ascontiguousarray(particles, dtype=np.float64),
        np.ascontiguousarray(chol, dtype=np.float64),
        np.ascontiguousarray(z, dtype=np.float64),
        float(scale),
    )


def warm_up() -> None:
    """Compile :func:`random_walk` (or load it from numba's cache) before it is needed."""
    random_walk(np.zeros((2, 3)), np.zeros((1, 3, 3)), np.zeros((1, 2, 3)), 1.0)
