"""Simulating segments (robot and pedestrians together), their features and their checks.

``simulate_segments`` runs B segments of ``robot.STEPS`` steps at once (numpy, vectorised over
segments and pedestrians). ``raw_features`` gives the five features of a segment
(``FEATURE_NAMES``), each a mean over its steps:

- ``progress``: the robot's advance towards the goal, (x_T − x_0) / (``MAX_SPEED`` · duration)
  (1 = full speed straight to the goal);
- ``proximity``: closeness to people, mean over states of max_j exp(−gap_j / 0.5), gap_j the
  distance between the robot's and pedestrian j's discs (m; 1 when touching);
- ``keep_right``: the side people are passed on: mean over states of
  Σ_j exp(−d_j² / (2 · 1.5²)) · tanh(ℓ_j / 0.5), ℓ_j pedestrian j's offset to the robot's left
  in its heading frame (positive: people on the robot's left, i.e. it keeps right);
- ``stopped``: mean over states of exp(−(v / 0.2)²) (1 while standing still);
- ``effort``: how hard the robot manoeuvres (its smoothness), mean over steps of
  ½[(a / ``MAX_ACCEL``)² + (ω / ``MAX_TURN``)²].

``segment_checks`` are the credibility checks (``report``): the smallest robot–pedestrian and
pedestrian–pedestrian gaps and whether every agent stays on the floor (``scene.on_floor``).
"""

from __future__ import annotations

import numpy as np

from app.navigation import pedestrians as pd
from app.navigation import robot as rb
from app.navigation.scene import on_floor

FEATURE_NAMES = ("progress", "proximity", "keep_right", "stopped", "effort")
PROXIMITY_SCALE = 0.5
SIDE_RANGE, SIDE_SCALE = 1.5, 0.5
STOP_SPEED = 0.2


def simulate_segments(
    robot0: np.ndarray,
    robot_params: np.ndarray,
    peds0: np.ndarray,
    ped_params: np.ndarray,
    t0: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Simulate B segments.

    Args:
        robot0: (B, 4) robot start states; robot_params: (B, 4) manoeuvre parameters.
        peds0: (B, P, 5) pedestrian start states; ped_params: (B, P, 6) behaviours.
        t0: (B,) each segment's start time within its query (s).

    Returns:
        robot (B, T + 1, 4), peds (B, P, T + 1, 5) states and the robot's controls (B, T, 2).
    """
    robot_params = np.asarray(robot_params, dtype=float)
    b, steps = len(robot0), rb.STEPS
    robot = np.empty((b, steps + 1, 4))
    peds = np.empty((b, peds0.shape[1], steps + 1, pd.STATE_COLUMNS))
    ctrl = np.empty((b, steps, 2))
    robot[:, 0], peds[:, :, 0] = robot0, peds0
    r, p = np.asarray(robot0, dtype=float), np.asarray(peds0, dtype=float)
    for k in range(steps):
        u = rb.controls(r, robot_params, k * rb.DT)
        ctrl[:, k] = u
        r, p = rb.step(r, u), pd.step(p, ped_params, r, t0 + k * rb.DT)
        robot[:, k + 1], peds[:, :, k + 1] = r, p
    return robot, peds, ctrl


def _relative(robot: np.ndarray, peds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pedestrian offsets in the robot's frame, (..., P, T) along and to the left."""
    dx = peds[..., 0] - robot[..., None, :, 0]
    dy = peds[..., 1] - robot[..., None, :, 1]
    c, s = np.cos(robot[..., None, :, 2]), np.sin(robot[..., None, :, 2])
    return dx * c + dy * s, -dx * s + dy * c


def robot_gaps(robot: np.ndarray, peds: np.ndarray) -> np.ndarray:
    """(..., P, T) distances between the robot's and each pedestrian's disc (m)."""
    d = np.linalg.norm(peds[..., :2] - robot[..., None, :, :2], axis=-1)
    return d - rb.RADIUS - pd.RADIUS


def pedestrian_gaps(peds: np.ndarray) -> np.ndarray:
    """(..., T) smallest distance between two pedestrians' discs at each state (m)."""
    pos = peds[..., :2]
    n = pos.shape[-3]
    gaps = [
        np.linalg.norm(pos[..., i, :, :] - pos[..., j, :, :], axis=-1) - 2 * pd.RADIUS
        for i in range(n)
        for j in range(i + 1, n)
    ]
    return np.min(gaps, axis=0)


def raw_features(robot: np.ndarray, peds: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
    """The five features (module docstring) of segments: (..., T+1, 4), (..., P, T+1, 5),
    (..., T, 2) → (..., 5)."""
    duration = ctrl.shape[-2] * rb.DT
    progress = (robot[..., -1, 0] - robot[..., 0, 0]) / (rb.MAX_SPEED * duration)
    gap = np.maximum(robot_gaps(robot, peds), 0.0)
    proximity = np.exp(-gap / PROXIMITY_SCALE).max(axis=-2).mean(axis=-1)
    along, left = _relative(robot, peds)
    weight = np.exp(-(along**2 + left**2) / (2 * SIDE_RANGE**2))
    keep_right = (weight * np.tanh(left / SIDE_SCALE)).sum(axis=-2).mean(axis=-1)
    stopped = np.exp(-((robot[..., 3] / STOP_SPEED) ** 2)).mean(axis=-1)
    effort = 0.5 * ((ctrl[..., 0] / rb.MAX_ACCEL) ** 2 + (ctrl[..., 1] / rb.MAX_TURN) ** 2)
    return np.stack([progress, proximity, keep_right, stopped, effort.mean(axis=-1)], axis=-1)


def segment_checks(robot: np.ndarray, peds: np.ndarray) -> dict[str, np.ndarray]:
    """Per segment (leading shape ...): ``robot_gap`` and ``ped_gap`` the smallest gaps (m,
    negative on overlap), ``robot_on_floor`` / ``peds_on_floor`` whether every state is."""
    return {
        "robot_gap": robot_gaps(robot, peds).min(axis=(-2, -1)),
        "ped_gap": pedestrian_gaps(peds).min(axis=-1),
        "robot_on_floor": on_floor(robot[..., :2], rb.RADIUS).all(axis=-1),
        "peds_on_floor": on_floor(peds[..., :2], pd.RADIUS).all(axis=(-2, -1)),
    }
