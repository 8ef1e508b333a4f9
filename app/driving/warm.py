"""Load (or compile) every compiled function of the driving world before it is needed.

numba compiles a function on its first call, or loads it from its cache beside the sources
(``app/driving/compiled/__pycache__``). A compile takes seconds to a minute; a load from the cache
costs a new process about a second. ``warm_up`` calls every compiled entry point of
``app.driving.compiled`` once, on the argument types production uses: ``make run`` and
``make test`` call it through ``scripts/warm_numba.py`` (so the cache is full), and the server
calls it in itself and in its planner processes at start-up (``LearningRuntime.warm_up``), so no
participant's request pays either. Before issue 27 the planner's fallback path
(``BatchObjective.__call__``) and the clips' ``contacts`` were left out: the first rating
item that needed the fallback after an install compiled it inside a request (8-34 s).
"""

from __future__ import annotations

import time

import numpy as np

from app.driving.compiled.batch import BatchObjective
from app.driving.compiled.contacts import contacts
from app.driving.compiled.objective import GRADIENTS, objective_and_gradient
from app.driving.compiled.world import RATING_ACCEL, env_segment, segment_plans, simulate_segments
from app.driving.planner import EnvCar, plan_continuations


def warm_up() -> float:
    """Call every compiled entry point once; the seconds it took."""
    t0 = time.perf_counter()
    ego = np.array([0.0, 0.0, np.pi / 2, 0.5])
    env = EnvCar(np.array([0.17, 0.3, np.pi / 2, 0.5]), 0, np.array([1.0, 0.25, 0.9, 0.3]))
    mean, std = np.zeros(5), np.ones(5)
    ws = [np.array([0.1, -0.5, 0.3, -0.2, 0.4]), np.array([-0.2, 0.1, 0.5, -0.6, 0.2])]
    for offroad in (0.0, 50.0):  # the paper's argmax, and rating clips
        plan_continuations(ws, ego, env, feature_mean=mean, feature_std=std,
                           rng=np.random.default_rng(0), restarts=1, maxiter=3,
                           offroad=offroad)  # fmt: skip
    controls = np.zeros((2, 5, 2))
    family, params = np.zeros(2, dtype=np.int64), np.tile(env.params, (2, 1))
    ego_states, env_states = simulate_segments(
        np.tile(ego, (2, 1)), controls, np.tile(env.state, (2, 1)), family, params
    )
    env_segment(np.tile(env.state, (2, 1)), ego_states, family, params)
    plan = segment_plans(env.state[None], ego[None], [env.family], env.params[None])[0]
    W = np.array(ws)
    for gradient in GRADIENTS:  # the rating clips' fallback scores its starts so
        objective = BatchObjective(
            ego, env.state, plan, W, np.zeros(2), 50.0, gradient=gradient,
            accel=RATING_ACCEL,
        )  # fmt: skip
        objective(np.arange(2), np.zeros((2, 2 * 5)))
        objective_and_gradient(np.zeros(2 * 5), ego, env.state, plan, W[0], 0.0, 50.0,
                               gradient=gradient)  # fmt: skip
    contacts(ego_states[0], env_states[0])  # every clip's collision flags and gap
    return time.perf_counter() - t0
