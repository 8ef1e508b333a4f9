"""Random inputs shared by the driving tests (each draws from the generator it is given, in a
fixed order, so a test's inputs stay the same for its seed)."""

from __future__ import annotations

import numpy as np

from app.driving.dynamics import INTERVALS
from app.driving.scenarios import Scenarios, sample_scenarios


def random_controls(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, INTERVALS, 2) controls: half uniform, half smooth 'driving' ones (gentle steer,
    varied throttle)."""
    u = rng.uniform(-1.0, 1.0, size=(n, INTERVALS, 2))
    smooth = rng.normal(0.0, 0.15, size=(n, 1, 2)) + rng.normal(0.0, 0.05, size=(n, INTERVALS, 2))
    smooth[..., 1] += rng.uniform(-0.5, 1.0, size=(n, 1))
    u[n // 2 :] = np.clip(smooth[n // 2 :], -1.0, 1.0)
    return u


def jittered_starts(rng: np.random.Generator, n: int) -> tuple[Scenarios, np.ndarray, np.ndarray]:
    """Scenarios of every family with the environment car's start jittered (E near the ego),
    so that every branch of its law (cut in done or not, yielding, following, clipped
    controls) and the overlap terms are reached: (scenarios, ego0 (n, 4), env0 (n, 4))."""
    scen = sample_scenarios(n, rng)
    ego0, env0 = scen.ego0.copy(), scen.env0.copy()
    env0[:, 0] += rng.normal(0.0, 0.05, n)
    env0[:, 1] += rng.normal(0.0, 0.1, n)
    env0[:, 2] += rng.normal(0.0, 0.1, n)
    env0[:, 3] = np.clip(env0[:, 3] + rng.normal(0.0, 0.2, n), -1.0, 1.0)
    return scen, ego0, env0


def random_poses(rng: np.random.Generator, n: int, spread: float) -> np.ndarray:
    """(n, 4) car states at rest: x, y uniform in [−spread, spread], any heading."""
    return np.column_stack(
        [rng.uniform(-spread, spread, (n, 2)), rng.uniform(0, 2 * np.pi, n), np.zeros(n)]
    )
