"""The paper's five driving features of a segment and their scaling (DESIGN.md section 2).

Each feature is the mean over the rows (states) it is given; a segment passes its
``STEPS + 1`` states, start state included. With σ = L/4 (L = ``LANE_WIDTH``):

- ``road_boundary``: Σ_{c = ±2L} exp(−(x − c)² / (2σ²)) — near a road edge;
- ``speed``: (v − 1)² — deviation from the speed limit 1;
- ``lane_centre``: Σ_{c ∈ {−L, 0, L}} exp(−(x − c)² / (2σ²)) — on a lane centre;
- ``proximity``: exp(−½[(d_h / 0.07)² + (d_w / 0.03)²]) — closeness to the environment car,
  where (d_h, d_w) is the ego position minus the environment car's position, expressed in the
  environment car's frame (d_h along its heading, d_w across it);
- ``heading``: sin θ — 1 when aligned with the road.

Bounds (``FEATURE_BOUNDS``), for any states, except ``speed`` which needs |v| ≤ 1:
road_boundary ∈ [0, 1 + e^{−128}] (its supremum, at an edge); speed ∈ [0, 4] (|v| ≤ 1 holds for
every trajectory of the world: the Euler update v ← 0.9 v + 0.1 u_a is a convex combination
when |u_a| ≤ 1 and |v_0| ≤ 1); lane_centre ∈ [0, 1 + 2e^{−8}] (its supremum, at the middle
lane centre where both side lanes add e^{−8}); proximity ∈ [0, 1]; heading ∈ [−1, 1].
"""

from __future__ import annotations

import math

import numpy as np

from app.driving.dynamics import LANE_CENTRES, LANE_WIDTH, ROAD_EDGES

FEATURE_NAMES = ("road_boundary", "speed", "lane_centre", "proximity", "heading")
SIGMA = LANE_WIDTH / 4
"""Width (road units) of the road-boundary and lane-centre Gaussians."""
PROXIMITY_ALONG = 0.07
"""Length scale of the proximity Gaussian along the environment car's heading."""
PROXIMITY_ACROSS = 0.03
"""Length scale of the proximity Gaussian across the environment car's heading."""
FEATURE_BOUNDS = {
    "road_boundary": (0.0, 1.0 + math.exp(-128.0)),
    "speed": (0.0, 4.0),
    "lane_centre": (0.0, 1.0 + 2.0 * math.exp(-8.0)),
    "proximity": (0.0, 1.0),
    "heading": (-1.0, 1.0),
}
"""Closed bounds of each raw feature (see the module docstring)."""
MIN_STD = 1e-12
"""A feature whose standard deviation is below this is scaled by 1 instead."""


def _gaussian_sum(x: np.ndarray, centres: tuple[float, ...]) -> np.ndarray:
    """Σ_c exp(−(x − c)² / (2σ²)) elementwise over ``x``."""
    return sum(np.exp(-((x - c) ** 2) / (2 * SIGMA**2)) for c in centres)


def proximity(ego_states: np.ndarray, env_states: np.ndarray) -> np.ndarray:
    """Per-state proximity exp(−½[(d_h/0.07)² + (d_w/0.03)²]).

    Args:
        ego_states, env_states: (..., 4) states (broadcast against each other).

    Returns:
        (...,) values in [0, 1]; 1 when the two cars' centres coincide.
    """
    ego_states = np.asarray(ego_states, dtype=float)
    env_states = np.asarray(env_states, dtype=float)
    dx = ego_states[..., 0] - env_states[..., 0]
    dy = ego_states[..., 1] - env_states[..., 1]
    c, s = np.cos(env_states[..., 2]), np.sin(env_states[..., 2])
    d_along = dx * c + dy * s
    d_across = -dx * s + dy * c
    return np.exp(-0.5 * ((d_along / PROXIMITY_ALONG) ** 2 + (d_across / PROXIMITY_ACROSS) ** 2))


def state_features(ego_states: np.ndarray, env_states: np.ndarray) -> np.ndarray:
    """The five features per state, before averaging.

    Args:
        ego_states: (..., T, 4) ego states; env_states: (..., T, 4) environment-car states
            (broadcast against ``ego_states``).

    Returns:
        (..., T, 5) per-state values in the order of ``FEATURE_NAMES``.
    """
    ego_states = np.asarray(ego_states, dtype=float)
    x, theta, v = ego_states[..., 0], ego_states[..., 2], ego_states[..., 3]
    prox = proximity(ego_states, env_states)
    road = _gaussian_sum(x, ROAD_EDGES)
    lane = _gaussian_sum(x, LANE_CENTRES)
    parts = np.broadcast_arrays(road, (v - 1.0) ** 2, lane, prox, np.sin(theta))
    return np.stack(parts, axis=-1)


def raw_features(ego_states: np.ndarray, env_states: np.ndarray) -> np.ndarray:
    """Raw (unscaled) features φ(ξ) of segments: means of the per-state features over time.

    Args:
        ego_states: (..., T, 4) ego states (a segment has T = STEPS + 1).
        env_states: (..., T, 4) environment-car states over the same time steps.

    Returns:
        (..., 5) features in the order of ``FEATURE_NAMES``; bounds in ``FEATURE_BOUNDS``.
    """
    return state_features(ego_states, env_states).mean(axis=-2)


def feature_scaling(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation (ddof 0) of each feature over all trajectories.

    Args:
        raw: (..., d) raw features; every leading index is one trajectory.

    Returns:
        (mean, std), each (d,); std entries below ``MIN_STD`` are replaced by 1.
    """
    flat = np.asarray(raw, dtype=float).reshape(-1, np.shape(raw)[-1])
    mean = flat.mean(axis=0)
    std = flat.std(axis=0)
    return mean, np.where(std < MIN_STD, 1.0, std)


def scale_features(raw: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Standardised features (raw − mean) / std; shapes (..., d), (d,), (d,) → (..., d)."""
    return (np.asarray(raw, dtype=float) - mean) / std
