"""Compile (or load from numba's cache) every function of the planner's compiled rollout.

numba compiles on first use and caches the machine code beside the sources
(``app/driving/__pycache__``). The first compile takes about a minute on a busy 2-core
machine; ``make run`` and ``make test`` call this once so that no participant request, and no
test with a timeout, pays it. Usage: ``.venv/bin/python scripts/warm_numba.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from app.driving.planner import EnvCar, plan_continuations  # noqa: E402
from app.driving.rollout import env_segment, simulate_segments  # noqa: E402


def main() -> None:
    """Plan one tiny rating item and simulate one segment through every compiled path."""
    t0 = time.perf_counter()
    ego = np.array([0.0, 0.0, np.pi / 2, 0.5])
    env = EnvCar(np.array([0.17, 0.3, np.pi / 2, 0.5]), 0, np.array([1.0, 0.25, 0.9, 0.3]))
    mean, std = np.zeros(5), np.ones(5)
    ws = [np.array([0.1, -0.5, 0.3, -0.2, 0.4]), np.array([-0.2, 0.1, 0.5, -0.6, 0.2])]
    for offroad in (0.0, 50.0):
        plan_continuations(
            ws,
            ego,
            env,
            feature_mean=mean,
            feature_std=std,
            rng=np.random.default_rng(0),
            restarts=1,
            maxiter=3,
            offroad=offroad,
        )
    controls = np.zeros((2, 5, 2))
    family, params = np.zeros(2, dtype=np.int64), np.tile(env.params, (2, 1))
    ego_states, _ = simulate_segments(
        np.tile(ego, (2, 1)), controls, np.tile(env.state, (2, 1)), family, params
    )
    env_segment(np.tile(env.state, (2, 1)), ego_states, family, params)
    print(f"numba functions ready in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
