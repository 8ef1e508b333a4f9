"""Car dynamics and road geometry of the driving world (DESIGN.md section 2).

Units: positions in road units (a lane is ``LANE_WIDTH`` wide), time in seconds, heading in
radians measured from the +x axis (θ = π/2 drives straight along the road, +y), speed in road
units per second. The model is the predecessor code's unicycle with friction 1
(Sadigh et al. RSS 2017; Bıyık & Sadigh CoRL 2018):

    x' = v cos θ,   y' = v sin θ,   θ' = v·u_s,   v' = u_a − v,

integrated with explicit Euler at ``DT``. Controls (steer u_s, accel u_a) are held piecewise
constant over ``INTERVALS`` intervals of ``STEPS_PER_INTERVAL`` steps, each in [−1, 1].
"""

from __future__ import annotations

import numpy as np

DT = 0.1
"""Time step (s)."""
STEPS = 50
"""Euler steps per segment (5 s)."""
INTERVALS = 5
"""Piecewise-constant control intervals per segment."""
STEPS_PER_INTERVAL = STEPS // INTERVALS
CONTROL_BOUNDS = (-1.0, 1.0)
"""Bounds of each control (steer and accel)."""

LANE_WIDTH = 0.17
LANE_CENTRES = (-LANE_WIDTH, 0.0, LANE_WIDTH)
ROAD_EDGES = (-2 * LANE_WIDTH, 2 * LANE_WIDTH)
ASPHALT_HALF_WIDTH = 1.5 * LANE_WIDTH
"""|x| of the outer lane lines: the asphalt; the shoulders lie between it and the road edges."""
ROAD_HALF_WIDTH = 2 * LANE_WIDTH
"""|x| of the road edges (the outer side of the shoulders)."""
CAR_LENGTH = 0.15
"""Car size along its heading."""
CAR_WIDTH = 0.075
"""Car size across its heading."""

STATE_NAMES = ("x", "y", "theta", "v")


def step(state: np.ndarray, control: np.ndarray) -> np.ndarray:
    """Advance states by one explicit Euler step of length ``DT``.

    Args:
        state: (..., 4) states (x, y, θ, v).
        control: (..., 2) controls (u_s, u_a); not clipped here.

    Returns:
        (..., 4) next states.
    """
    x, y, theta, v = np.moveaxis(np.asarray(state, dtype=float), -1, 0)
    steer, accel = np.moveaxis(np.asarray(control, dtype=float), -1, 0)
    return np.stack(
        [
            x + DT * v * np.cos(theta),
            y + DT * v * np.sin(theta),
            theta + DT * v * steer,
            v + DT * (accel - v),
        ],
        axis=-1,
    )


def rollout(state0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """Simulate cars from ``state0`` under piecewise-constant controls.

    Args:
        state0: (..., 4) initial states (x, y, θ, v).
        controls: (..., K, 2) controls per interval (K = ``INTERVALS`` for a segment), each held
            for ``STEPS_PER_INTERVAL`` steps. Leading shapes broadcast against ``state0``.

    Returns:
        (..., K·STEPS_PER_INTERVAL + 1, 4) states; row 0 is ``state0``.
    """
    state0 = np.asarray(state0, dtype=float)
    controls = np.asarray(controls, dtype=float)
    shape = np.broadcast_shapes(state0.shape[:-1], controls.shape[:-2])
    per_step = np.repeat(controls, STEPS_PER_INTERVAL, axis=-2)
    per_step = np.broadcast_to(per_step, (*shape, *per_step.shape[-2:]))
    n_steps = per_step.shape[-2]
    x, y, theta, v = (np.array(c) for c in np.broadcast_to(state0, (*shape, 4)).T)
    out = np.empty((4, n_steps + 1, *shape[::-1]))
    out[:, 0] = x, y, theta, v
    steer_all = per_step[..., 0].T
    accel_all = per_step[..., 1].T
    for t in range(n_steps):
        # All right-hand sides use the current state (explicit Euler).
        x, y, theta, v = (
            x + DT * v * np.cos(theta),
            y + DT * v * np.sin(theta),
            theta + DT * v * steer_all[t],
            v + DT * (accel_all[t] - v),
        )
        out[:, t + 1] = x, y, theta, v
    return np.ascontiguousarray(out.T)


def nearest_lane(x: np.ndarray) -> np.ndarray:
    """Index in {−1, 0, 1} of the lane centre nearest to lateral position(s) ``x`` (road units)."""
    return np.clip(np.rint(np.asarray(x, dtype=float) / LANE_WIDTH), -1, 1).astype(np.int64)


def in_collision(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether two cars' footprints (``CAR_LENGTH`` × ``CAR_WIDTH`` rectangles) overlap.

    Separating-axis test on the two oriented rectangles: they are disjoint iff the projections
    of their centre offset onto one of the four edge normals exceed the summed half extents.

    Args:
        a, b: (..., 4) car states; only x, y, θ are used.

    Returns:
        (...,) bool, True where the rectangles overlap (touching counts as overlap).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    d = b[..., :2] - a[..., :2]
    half = np.array([CAR_LENGTH / 2, CAR_WIDTH / 2])
    frames = []
    for theta in (a[..., 2], b[..., 2]):
        along = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
        across = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
        frames.append((along, across))
    separated = np.zeros(d.shape[:-1], dtype=bool)
    for axes in frames:
        for axis in axes:
            extent = sum(
                half[i] * np.abs(np.sum(f[i] * axis, axis=-1)) for f in frames for i in range(2)
            )
            separated |= np.abs(np.sum(d * axis, axis=-1)) > extent
    return ~separated


def lateral_extent(theta: np.ndarray) -> np.ndarray:
    """Half-width across the road (x) of a car footprint with heading θ (…,) → (…,)."""
    theta = np.asarray(theta, dtype=float)
    return 0.5 * CAR_LENGTH * np.abs(np.cos(theta)) + 0.5 * CAR_WIDTH * np.abs(np.sin(theta))


def footprint_corners(state: np.ndarray) -> np.ndarray:
    """Corners of cars' footprints, in order around the rectangle.

    Args:
        state: (..., 4) car states; only x, y, θ are used.

    Returns:
        (..., 4, 2) corner positions (x, y).
    """
    state = np.asarray(state, dtype=float)
    c, s = np.cos(state[..., 2]), np.sin(state[..., 2])
    along = np.array([1, 1, -1, -1]) * (CAR_LENGTH / 2)
    across = np.array([1, -1, -1, 1]) * (CAR_WIDTH / 2)
    x = state[..., 0, None] + along * c[..., None] - across * s[..., None]
    y = state[..., 1, None] + along * s[..., None] + across * c[..., None]
    return np.stack([x, y], axis=-1)


def _corner_to_edges(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Smallest distance from any corner of p (..., 4, 2) to any edge of polygon q (..., 4, 2)."""
    s0 = q[..., None, :, :]
    d = np.roll(q, -1, axis=-2)[..., None, :, :] - s0
    rel = p[..., :, None, :] - s0
    t = np.clip(np.sum(rel * d, axis=-1) / np.sum(d * d, axis=-1), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * d, axis=-1).min(axis=(-2, -1))


def footprint_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance between two cars' footprints (road units); 0 where they overlap or touch.

    For disjoint convex polygons the distance is attained between a corner of one and an edge
    of the other, so it is the smallest of the 32 corner–edge distances.

    Args:
        a, b: (..., 4) car states (broadcast against each other).

    Returns:
        (...,) non-negative distances.
    """
    a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    ca, cb = footprint_corners(a), footprint_corners(b)
    gap = np.minimum(_corner_to_edges(ca, cb), _corner_to_edges(cb, ca))
    return np.where(in_collision(a, b), 0.0, gap)
