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
