"""Locally optimal ego continuations for a reward w: the validation and rating clips.

The planner maximises R(ξ) = w · φ_scaled(ξ) (the paper's linear reward, with the database's
feature scaling), minus an optional feasibility penalty for rating clips, over the ego's
INTERVALS × 2 control parameters within [−1, 1], by L-BFGS-B from several random starts
(DESIGN.md section 2, "Validation trajectories"): the objective and its exact gradient come
from the compiled world by a reverse-mode adjoint (``compiled.objective``), minimised by the
compiled L-BFGS-B (``compiled.batch.BatchObjective.minimise``: every run of an item in one
compiled call, no Python per iteration; it reproduces scipy's iterates, see docs/driving.md,
"Planner"). That is the one production path (``COMPILED``); ``app.driving.reference`` plugs
the planners it replaced (scipy's L-BFGS-B in lockstep, forward-mode tangents, finite
differences) into the same functions through ``optimiser=``, for tests and the bench only.

The environment car is either reactive (an ``EnvCar``: it is re-simulated against every
candidate ego trajectory, as in the query database) or a fixed (STEPS + 1, 4) state array.
See docs/driving.md, "Planner".
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from app.driving.clips import segment_clip
from app.driving.compiled.batch import BatchObjective
from app.driving.compiled.world import (
    RATING_ACCEL,
    parameters_of,
    physical_controls,
    segment_plans,
    simulate_plan,
    simulate_segments,
)
from app.driving.dynamics import CONTROL_BOUNDS, DT, INTERVALS, STEPS, rollout
from app.driving.features import raw_features, scale_features
from app.driving.quality import rating_clip_ok
from app.driving.scenarios import FAMILIES

OFFROAD_PENALTY = 50.0
"""Weight ρ of the optional feasibility term for rating clips (``compiled.world._feasibility``:
the ego footprint near the outer lane lines, heading beyond 20°, clearance to the environment car
below 0.02; issue 10 item 5, issue 27), with a feasible-clip fallback (``SAFE_ACCELS``). Not a
reward feature: road_boundary peaks on the road edges and is 0 far off the road, so a plain
w·φ optimum can ride the shoulder or leave the road entirely. The study server plans rating
clips with it (and ``RATING_ACCEL``); the default planner is the paper's argmax."""


@dataclass(frozen=True)
class EnvCar:
    """A reactive environment car at a segment start: state (4,), family index, params (4,)."""

    state: np.ndarray
    family: int
    params: np.ndarray


EnvModel = EnvCar | np.ndarray


@dataclass(frozen=True)
class PlannedSegment:
    """A planned ego segment: controls (INTERVALS, 2), states and env_states (STEPS + 1, 4),
    scaled and raw features (d,), the reward w · features, and the scenario family."""

    controls: np.ndarray
    states: np.ndarray
    env_states: np.ndarray
    features: np.ndarray
    raw_features: np.ndarray
    reward: float
    scenario: str | None = None

    def clip(self, *, t0: float = STEPS * DT, extra: dict | None = None) -> dict:
        """The JSON-able clip of the segment (default start time: after a q0 demo)."""
        return segment_clip(
            self.states,
            self.env_states,
            self.raw_features,
            self.features,
            scenario=self.scenario,
            t0=t0,
            extra=extra,
        )


EXACT_ITERATIONS = 2
"""The planner runs up to this many times ``maxiter`` L-BFGS-B iterations per start (most
finite-difference runs stopped at ``maxiter`` unconverged; exact iterations are cheap)."""


class Optimiser(Protocol):
    """How the planner minimises its runs: ``COMPILED`` in production (``reference.py`` has
    the others). ``args`` is (ego_state, env, feature_mean, feature_std, ρ, accel)."""

    iterations: int
    """Multiple of ``maxiter`` the main runs may take."""

    def runs(self, starts: np.ndarray, W: np.ndarray, args: tuple, maxiter: int) -> list:
        """(x, f to minimise) of L-BFGS-B from every start (R, k), run r with weights W[r]."""
        ...

    def values(self, points: np.ndarray, W: np.ndarray, args: tuple) -> np.ndarray:
        """f to minimise (R,) at the parameters ``points`` (R, k), row r with weights W[r]."""
        ...


def batch_objective(W: np.ndarray, args: tuple, **options: object) -> BatchObjective:
    """The compiled objective of runs with weights W (R, d) from the start in ``args``
    (``options``: ``BatchObjective``'s, e.g. the reference's ``gradient``)."""
    ego_state, env, mean, std, penalty, accel = args
    A = W / std
    offsets = np.sum(A * mean, axis=1)
    if isinstance(env, EnvCar):
        plan = segment_plans(env.state[None], ego_state[None], [env.family], env.params[None])
        return BatchObjective(ego_state, env.state, plan[0], A, offsets, penalty, accel=accel,
                              **options)  # fmt: skip
    fixed = np.asarray(env, dtype=float)
    return BatchObjective(ego_state, fixed[0], np.zeros(11), A, offsets, penalty, fixed,
                          accel=accel, **options)  # fmt: skip


class CompiledLBFGSB:
    """The production optimiser: the compiled adjoint objective minimised by the compiled
    L-BFGS-B (``BatchObjective.minimise``, warm restarts), all runs in one compiled call."""

    iterations = EXACT_ITERATIONS

    def objective(self, W: np.ndarray, args: tuple) -> BatchObjective:
        """The compiled objective of runs with weights W (R, d)."""
        return batch_objective(W, args)

    def runs(self, starts: np.ndarray, W: np.ndarray, args: tuple, maxiter: int) -> list:
        """(x, f to minimise) of every run from ``starts`` (R, k)."""
        X, F, _ = self.objective(W, args).minimise(starts, maxiter)
        return list(zip(X, F, strict=True))

    def values(self, points: np.ndarray, W: np.ndarray, args: tuple) -> np.ndarray:
        """f to minimise (R,) at ``points`` (R, k)."""
        return -self.objective(W, args)(np.arange(len(points)), points)[0]


COMPILED = CompiledLBFGSB()
"""The planner's optimiser (the default of every planning function)."""


def plan_continuations(
    ws: Sequence[np.ndarray],
    ego_state: np.ndarray,
    env: EnvModel,
    *,
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
    rng: np.random.Generator,
    restarts: int = 5,
    maxiter: int = 100,
    offroad: float = 0.0,
    accel: tuple[float, float] | None = None,
    optimiser: Optimiser = COMPILED,
) -> list[PlannedSegment]:
    """The ego segment from ``ego_state`` that locally maximises w · φ_scaled (minus
    ``offroad`` × the feasibility penalty of rating clips, when ``offroad`` > 0), for every w
    of ``ws``: L-BFGS-B from ``restarts`` starts per w, all runs in lockstep.

    Args:
        ws: reward weight vectors (d,) on the scaled features.
        ego_state: (4,) ego state at the segment start.
        env: an ``EnvCar`` (reactive) or the environment car's fixed (STEPS + 1, 4) states.
        feature_mean, feature_std: (d,) scaling of the query database.
        rng: draws the uniform starting controls, (len(ws), restarts, 2·INTERVALS) in that
            order (deterministic for a seed).
        maxiter: L-BFGS-B iteration limit per start.
        offroad: weight ρ of the feasibility penalty (``compiled.world._feasibility``: the footprint
            past the outer lane lines less 0.01, heading beyond 20°, separating-axis clearance
            to the environment car below 0.02), e.g. ``OFFROAD_PENALTY`` for rating clips.
        accel: bounds of the acceleration controls; None: ``RATING_ACCEL`` (never reverse)
            for rating clips (``offroad`` > 0), the control box otherwise. The optimiser's
            parameters stay in [−1, 1] (``physical_controls``), so the control box plans
            exactly as the paper's argmax did.
        optimiser: how the runs are minimised; ``COMPILED`` (production) unless a reference
            planner of ``app.driving.reference`` is compared with it.

    With ``offroad`` > 0 each w's plan is its best run that passes
    ``quality.rating_clip_ok`` (the query database's bar), else the best passing plan from
    ``SAFE_ACCELS``, else its best run (the caller checks and replans).
    """
    W = np.array([np.asarray(w, dtype=float) for w in ws])
    ego_state = np.asarray(ego_state, dtype=float)
    if accel is None:
        accel = RATING_ACCEL if offroad > 0 else CONTROL_BOUNDS
    args = (ego_state, env, feature_mean, feature_std, offroad, accel)
    starts = rng.uniform(-1.0, 1.0, size=(len(W), restarts, 2 * INTERVALS))
    starts, W_runs = starts.reshape(-1, 2 * INTERVALS), np.repeat(W, restarts, 0)
    results = optimiser.runs(starts, W_runs, args, optimiser.iterations * maxiter)
    runs = [results[j * restarts : (j + 1) * restarts] for j in range(len(W))]
    simulate = _simulator(ego_state, env)
    controls, feasible = _best_controls(runs, simulate, accel, feasible_only=offroad > 0)
    if offroad > 0:
        for j in np.flatnonzero(~feasible):
            controls[j] = _feasible_fallback(runs[j], W[j], args, maxiter, optimiser, simulate)
    return _segments(controls, W, simulate, env, feature_mean, feature_std)


SAFE_ACCELS = (1.0, 0.75, 0.5, 0.25, 0.0, -0.5, -1.0)
"""Constant accelerations of the extra starts (straight on) tried only for a rating clip whose
restarts all fail the checks (e.g. braking in front of a tailgater), within the planner's
acceleration bounds."""


def safe_starts(accel: tuple[float, float]) -> np.ndarray:
    """Optimiser parameters (n, 2·INTERVALS) of the ``SAFE_ACCELS`` starts within ``accel``."""
    levels = sorted({float(np.clip(a, *accel)) for a in SAFE_ACCELS}, reverse=True)
    controls = np.array([np.tile([0.0, a], (INTERVALS, 1)) for a in levels])
    return parameters_of(controls, accel)


def _best_controls(runs, simulate, accel, *, feasible_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """Controls (n, INTERVALS, 2) of each weight vector's best run (runs: n lists of equally
    many (parameters, f to minimise)); with ``feasible_only``, the best run passing
    ``quality.rating_clip_ok`` where one does (all candidates simulated in one compiled call).
    Also whether each choice passes (n,)."""
    ranked = [sorted(results, key=lambda res: res[1]) for results in runs]
    X = physical_controls(np.array([[x for x, _ in rk] for rk in ranked]), accel)
    if not feasible_only:
        return X[:, 0].copy(), np.ones(len(X), dtype=bool)
    ok = rating_clip_ok(*simulate(X.reshape(-1, INTERVALS, 2))).reshape(X.shape[:2])
    return X[np.arange(len(X)), np.argmax(ok, axis=1)], ok.any(axis=1)


def _feasible_fallback(results, w, args, maxiter, optimiser, simulate) -> np.ndarray:
    """Controls of the best passing plan for w among the runs from ``safe_starts``, those
    starts themselves and ``results``; of the best of them all when none passes."""
    accel = args[-1]
    starts = safe_starts(accel)
    W = np.tile(w, (len(starts), 1))
    extra = optimiser.runs(starts, W, args, maxiter)
    start_f = optimiser.values(starts, W, args)
    candidates = [*extra, *zip(starts, start_f, strict=True), *results]
    return _best_controls([candidates], simulate, accel, feasible_only=True)[0][0]


def _simulator(ego_state: np.ndarray, env: EnvModel):
    """controls (B, INTERVALS, 2) → (ego, env) states (B, STEPS + 1, 4) from ``ego_state``:
    the compiled rollout with E's segment plan computed once, or the numpy ego rollout
    beside a fixed E."""
    if isinstance(env, EnvCar):
        plan = segment_plans(env.state[None], ego_state[None], [env.family], env.params[None])[0]
        return lambda controls: simulate_plan(ego_state, env.state, plan, controls)
    fixed = np.asarray(env, dtype=float)

    def beside_fixed(controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        controls = np.asarray(controls, dtype=float)
        ego = rollout(np.broadcast_to(ego_state, (len(controls), 4)), controls)
        return ego, np.broadcast_to(fixed, ego.shape)

    return beside_fixed


def _segments(controls, W, simulate, env, mean, std) -> list[PlannedSegment]:
    """PlannedSegments of controls (n, INTERVALS, 2), segment j scored with W[j]."""
    ego, env_states = simulate(controls)
    scenario = FAMILIES[env.family] if isinstance(env, EnvCar) else None
    raw = raw_features(ego, env_states)
    scaled = scale_features(raw, mean, std)
    return [
        PlannedSegment(controls[j], ego[j], np.array(env_states[j]), scaled[j], raw[j],
                       float(scaled[j] @ W[j]), scenario)
        for j in range(len(controls))
    ]  # fmt: skip


def plan_for_query(
    db,
    query_index: int,
    w: np.ndarray,
    rng: np.random.Generator,
    *,
    restarts: int = 5,
    offroad: float = 0.0,
) -> PlannedSegment:
    """Plan the continuation of query ``query_index``'s q0 demo for w (a validation clip).

    ``db`` is a ``QueryDatabase``; the segment starts at q0's last ego and environment-car
    states, with the query's reactive environment car and the database's scaling.
    """
    start = query_start(db, query_index)
    return _plan_from(db, start, [w], rng, restarts, offroad, COMPILED)[0]


def _plan_from(db, start, ws, rng, restarts, offroad, optimiser) -> list[PlannedSegment]:
    """Plan from a query start (ego state, env car) with the database's feature scaling."""
    ego_state, env = start
    return plan_continuations(
        ws,
        ego_state,
        env,
        feature_mean=db.feature_mean,
        feature_std=db.feature_std,
        rng=rng,
        restarts=restarts,
        offroad=offroad,
        optimiser=optimiser,
    )


def query_start(db, query_index: int) -> tuple[np.ndarray, EnvCar]:
    """The ego state (4,) and ``EnvCar`` at the end of a database query's q0 demo.

    Re-simulates q0 alone with the compiled rollout (equal to ``db.tree_states`` to ~1e-15).
    """
    q = int(np.arange(len(db))[query_index])
    family, params = int(db.family[q]), db.scenario_params[q]
    ego, env = simulate_segments(
        db.ego_initial[q : q + 1], db.controls[q : q + 1, 0].astype(np.float64),
        db.env_initial[q : q + 1], db.family[q : q + 1], params[None],
    )  # fmt: skip
    return ego[0, -1], EnvCar(env[0, -1], family, params)


def plan_validation(
    db,
    query_index: int,
    weights: Mapping[str, np.ndarray],
    rng: np.random.Generator,
    *,
    restarts: int = 5,
    offroad: float = 0.0,
    optimiser: Optimiser = COMPILED,
) -> dict[str, PlannedSegment]:
    """Plan the continuation of a query's q0 demo for each named weight vector (all runs in
    lockstep, see :func:`plan_continuations`). Equal vectors are planned once and share the
    plan (with different starts they could land in different optima of one reward)."""
    start, distinct, of = query_start(db, query_index), [], {}
    for name, w in weights.items():
        same = [i for i, u in enumerate(distinct) if np.array_equal(u, w)]
        of[name] = same[0] if same else len(distinct)
        if not same:
            distinct.append(np.asarray(w))
    plans = _plan_from(db, start, distinct, rng, restarts, offroad, optimiser)
    return {name: plans[i] for name, i in of.items()}
