"""Random ego control parameters for the query database.

A segment's controls are (INTERVALS, 2) values (steer, accel) in [−1, 1]. Two samplers are
mixed, chosen per segment:

- ``uniform`` (probability ``random_fraction``): every control uniform in [−1, 1], the
  predecessor work's random queries;
- ``driving``: a random target lane (uniform over the three) and target speed (uniform in
  ``TARGET_SPEED``), tracked by a coarse feedback law evaluated at each interval start plus
  Gaussian noise (std ``CONTROL_NOISE``), clipped to [−1, 1]. These look like deliberate
  driving (lane keeping, lane changes, speeding up, braking) and keep most clips on the road.

Controls are rounded to float32 precision, so the stored float32 values re-create every
trajectory exactly.
"""

from __future__ import annotations

import numpy as np

from app.driving.dynamics import DT, INTERVALS, LANE_WIDTH, STEPS_PER_INTERVAL, rollout

TARGET_SPEED = (0.2, 1.0)
CONTROL_NOISE = 0.15
LATERAL_GAIN = 1.0
RANDOM_FRACTION = 0.3
"""Default probability that a segment's controls are uniform random."""


def quantise(controls: np.ndarray) -> np.ndarray:
    """Controls rounded to float32 precision and returned as float64 (shape unchanged)."""
    return np.asarray(controls, dtype=np.float32).astype(np.float64)


def uniform_controls(m: int, rng: np.random.Generator) -> np.ndarray:
    """(m, INTERVALS, 2) controls uniform in [−1, 1], float32-quantised."""
    return quantise(rng.uniform(-1.0, 1.0, size=(m, INTERVALS, 2)))


def driving_controls(ego_start: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Lane/speed-tracking controls with noise from the given start states.

    Args:
        ego_start: (m, 4) ego states at the segment start.

    Returns:
        (m, INTERVALS, 2) float32-quantised controls in [−1, 1].
    """
    m = len(ego_start)
    x_target = rng.integers(-1, 2, size=m) * LANE_WIDTH
    v_target = rng.uniform(*TARGET_SPEED, size=m)
    noise = rng.normal(0.0, CONTROL_NOISE, size=(m, INTERVALS, 2))
    hold = STEPS_PER_INTERVAL * DT
    state = np.asarray(ego_start, dtype=float)
    controls = np.empty((m, INTERVALS, 2))
    for k in range(INTERVALS):
        x, _, theta, v = state.T
        v_eff = np.maximum(v, 0.3)
        # Lateral error from where the car will be mid-interval, to damp overshoot.
        x_ahead = x + v * np.cos(theta) * hold / 2
        theta_target = np.pi / 2 - np.clip(LATERAL_GAIN * (x_target - x_ahead) / v_eff, -0.4, 0.4)
        steer = (theta_target - theta) / (v_eff * hold)
        accel = v_target + 0.5 * (v_target - v)
        raw = np.stack([steer, accel], axis=-1) + noise[:, k]
        controls[:, k] = quantise(np.clip(raw, -1.0, 1.0))
        state = rollout(state, controls[:, k : k + 1])[:, -1]
    return controls


def sample_controls(
    ego_start: np.ndarray, rng: np.random.Generator, random_fraction: float = RANDOM_FRACTION
) -> np.ndarray:
    """Controls for segments starting at ``ego_start`` (m, 4), mixing the two samplers.

    Returns:
        (m, INTERVALS, 2) float32-quantised controls in [−1, 1].
    """
    ego_start = np.asarray(ego_start, dtype=float)
    m = len(ego_start)
    use_uniform = rng.uniform(size=m) < random_fraction
    controls = driving_controls(ego_start, rng)
    controls[use_uniform] = uniform_controls(int(use_uniform.sum()), rng)
    return controls
