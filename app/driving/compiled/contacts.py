"""The clips' collision flags and footprint gap, compiled (numba): equal to
``dynamics.in_collision`` and ``quality.gaps`` at ~1/50 of their cost."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.driving import quality as _quality
from app.driving.compiled.world import _HL, _HW, _owned

_FAR = _quality._FAR  # the centre distance beyond which quality.gaps does not look closer
_CORNER_ALONG = np.array([1.0, 1.0, -1.0, -1.0]) * _HL
_CORNER_ACROSS = np.array([1.0, -1.0, -1.0, 1.0]) * _HW


@njit(cache=True, error_model="numpy")
def _corners(z, out):
    c, s = math.cos(z[2]), math.sin(z[2])
    for k in range(4):
        out[k, 0] = z[0] + _CORNER_ALONG[k] * c - _CORNER_ACROSS[k] * s
        out[k, 1] = z[1] + _CORNER_ALONG[k] * s + _CORNER_ACROSS[k] * c


@njit(cache=True, error_model="numpy")
def _corner_to_edges(p, q):
    best = np.inf
    for j in range(4):
        for k in range(4):
            k1 = (k + 1) % 4
            dx, dy = q[k1, 0] - q[k, 0], q[k1, 1] - q[k, 1]
            rx, ry = p[j, 0] - q[k, 0], p[j, 1] - q[k, 1]
            t = min(max((rx * dx + ry * dy) / (dx * dx + dy * dy), 0.0), 1.0)
            ex, ey = rx - t * dx, ry - t * dy
            best = min(best, math.sqrt(ex * ex + ey * ey))
    return best


@njit(cache=True, error_model="numpy")
def _contact_rows(ego, env, hits, gap):
    """Per state t: the footprints overlap (separating-axis test, touching counts) and the
    footprint gap (0 when they overlap; ≥ 0.1 beyond ``_FAR``), as ``dynamics.in_collision``
    and ``quality.gaps`` compute them."""
    ax = np.empty((4, 2))
    ca, cb = np.empty((4, 2)), np.empty((4, 2))
    for t in range(ego.shape[0]):
        a, b = ego[t], env[t]
        dx, dy = b[0] - a[0], b[1] - a[1]
        c0, s0, c1, s1 = math.cos(a[2]), math.sin(a[2]), math.cos(b[2]), math.sin(b[2])
        ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1] = c0, s0, -s0, c0
        ax[2, 0], ax[2, 1], ax[3, 0], ax[3, 1] = c1, s1, -s1, c1
        separated = False
        for i in range(4):
            u, v = ax[i, 0], ax[i, 1]
            extent = 0.0
            for f in range(2):
                extent += _HL * abs(ax[2 * f, 0] * u + ax[2 * f, 1] * v)
                extent += _HW * abs(ax[2 * f + 1, 0] * u + ax[2 * f + 1, 1] * v)
            if abs(dx * u + dy * v) > extent:
                separated = True
        hits[t] = not separated
        centre = math.hypot(dx, dy)
        if centre >= _FAR:
            gap[t] = max(centre - _FAR + 0.1, 0.1)
        elif not separated:
            gap[t] = 0.0
        else:
            _corners(a, ca)
            _corners(b, cb)
            gap[t] = min(_corner_to_edges(ca, cb), _corner_to_edges(cb, ca))


def contacts(ego: np.ndarray, env: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(overlap (T,) bool, footprint gap (T,)) of two cars' states (T, 4): compiled, equal to
    ``dynamics.in_collision`` and ``quality.gaps`` (to rounding) at ~1/50 of their cost, for
    the clips' collision flags and minimum gap."""
    ego, env = _owned(ego), _owned(env)
    if ego.ndim != 2 or ego.shape != env.shape or ego.shape[1] != 4:
        raise ValueError("ego and environment states must both have shape (T, 4)")
    hits, gap = np.empty(len(ego), dtype=np.bool_), np.empty(len(ego))
    _contact_rows(ego, env, hits, gap)
    return hits, gap
