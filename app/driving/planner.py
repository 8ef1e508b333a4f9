"""Locally optimal ego continuations for a reward w, and the validation weights of the study.

The planner maximises R(ξ) = w · φ_scaled(ξ) (the paper's linear reward, with the database's
feature scaling), minus an optional feasibility penalty for rating clips, over the ego's
INTERVALS × 2 control parameters within [−1, 1], with scipy's L-BFGS-B from several random
starts (DESIGN.md section 2, "Validation trajectories"). Three gradient methods:

- "exact" (default): objective and exact gradient from the compiled rollout
  (``app.driving.rollout``) by a reverse-mode adjoint, minimised by the compiled L-BFGS-B
  (``rollout.BatchObjective.minimise``: every run of an item in one compiled call, no Python
  per iteration; it reproduces scipy's iterates, see docs/driving.md, "Planner");
- "scipy": the same gradients with scipy's L-BFGS-B routine driven in reverse communication,
  all runs in lockstep, one compiled batch per round (the previous default);
- "forward": forward-mode tangents with scipy's routine (the first exact planner);
- "fd" (the reference): central finite differences, all 2·10 + 1 rollouts of the numpy world
  in one vectorised batch, runs in lockstep threads of ``scipy.optimize.minimize``.

The environment car is either reactive (an ``EnvCar``: it is re-simulated against every
candidate ego trajectory, as in the query database) or a fixed (STEPS + 1, 4) state array.
See docs/driving.md, "Planner".
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import _lbfgsb, minimize
from threadpoolctl import ThreadpoolController

from app.driving.clips import segment_clip
from app.driving.compiled.world import (
    RATING_ACCEL,
    BatchObjective,
    feasibility,
    parameters_of,
    physical_controls,
    segment_plans,
    simulate_plan,
    simulate_segments,
)
from app.driving.dynamics import CONTROL_BOUNDS, DT, INTERVALS, STEPS, rollout
from app.driving.features import raw_features, scale_features
from app.driving.quality import rating_clip_ok
from app.driving.scenarios import FAMILIES, env_segment

_FACTR = 2.2204460492503131e-09 / np.finfo(float).eps
_PGTOL = 1e-5
"""scipy L-BFGS-B's default ftol (as factr) and gtol, which ``minimize`` passes."""
FD_STEP = 1e-6
"""Central finite-difference step on the controls."""
OFFROAD_PENALTY = 50.0
"""Weight ρ of the optional feasibility term for rating clips (``rollout.feasibility``: the ego
footprint near the outer lane lines, heading beyond 20°, clearance to the environment car
below 0.02; issue 10 item 5, issue 27), with a feasible-clip fallback (``SAFE_ACCELS``). Not a
reward feature: road_boundary peaks on the road edges and is 0 far off the road, so a plain
w·φ optimum can ride the shoulder or leave the road entirely. The study server plans rating
clips with it (and ``rollout.RATING_ACCEL``); the default planner is the paper's argmax."""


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


def simulate_continuations(
    controls: np.ndarray, ego_state: np.ndarray, env: EnvModel
) -> tuple[np.ndarray, np.ndarray]:
    """Ego and environment states, each (B, STEPS + 1, 4), for controls (B, INTERVALS, 2)."""
    controls = np.asarray(controls, dtype=float)
    ego = rollout(np.broadcast_to(ego_state, (len(controls), 4)), controls)
    if isinstance(env, EnvCar):
        b = len(controls)
        family = np.full(b, env.family)
        env_states = env_segment(
            np.tile(env.state, (b, 1)), ego, family, np.tile(env.params, (b, 1))
        )
    else:
        env_states = np.broadcast_to(np.asarray(env, dtype=float), ego.shape)
    return ego, env_states


def continuation_rewards(
    w: np.ndarray,
    controls: np.ndarray,
    ego_state: np.ndarray,
    env: EnvModel,
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
) -> np.ndarray:
    """Rewards w · φ_scaled, shape (B,), of continuations with controls (B, INTERVALS, 2)."""
    ego, env_states = simulate_continuations(controls, ego_state, env)
    scaled = scale_features(raw_features(ego, env_states), feature_mean, feature_std)
    return scaled @ np.asarray(w, dtype=float)


def _rewards(batch, W, ego_state, env, mean, std, penalty, accel) -> np.ndarray:
    """Reward − penalty·feasibility of parameters ``batch`` (B, 2·INTERVALS) (accelerations
    mapped onto ``accel``), row b scored with W[b]; row by row (sum of products, no BLAS), so
    a row's value does not depend on the batch it is in."""
    controls = physical_controls(batch, accel)
    ego, env_states = simulate_continuations(controls, ego_state, env)
    r = np.sum(scale_features(raw_features(ego, env_states), mean, std) * W, axis=1)
    if penalty:
        r = r - penalty * feasibility(ego, env_states)
    return r


def _objectives(X, W, ego_state, env, mean, std, penalty, accel):
    """Negative objectives (B,) and their central-difference gradients (B, k) at controls
    X (B, k) for reward weights W (B, d): all B·(2k + 1) rollouts in one batch."""
    B, k = X.shape
    steps = FD_STEP * np.eye(k)
    batch = np.concatenate([X[:, None], X[:, None] + steps, X[:, None] - steps], axis=1)
    W_rows = np.repeat(W, 2 * k + 1, axis=0)
    r = _rewards(batch.reshape(-1, k), W_rows, ego_state, env, mean, std, penalty, accel)
    r = r.reshape(B, 2 * k + 1)
    return -r[:, 0], -(r[:, 1 : k + 1] - r[:, k + 1 :]) / (2 * FD_STEP)


class _Lockstep:
    """Runs several L-BFGS-B minimisations in lockstep, one thread each, evaluating all their
    pending objectives in one vectorised batch: the environment car's per-step Python loop
    is paid once per round instead of once per run. Each run sees exactly the values it would
    see alone (rows are scored independently), so the results equal sequential runs."""

    def __init__(self, evaluate, runs: int) -> None:
        self._evaluate = evaluate  # (ids, X) -> (f (B,), g (B, k))
        self._cond = threading.Condition()
        self._pending: dict[int, np.ndarray] = {}
        self._results: dict[int, tuple[float, np.ndarray]] = {}
        self._active = runs
        self._error: BaseException | None = None

    def objective(self, x: np.ndarray, run: int) -> tuple[float, np.ndarray]:
        with self._cond:
            self._pending[run] = np.array(x, dtype=float)
            self._flush()
            while run not in self._results:
                if self._error is not None:
                    raise RuntimeError("a batched planner evaluation failed") from self._error
                self._cond.wait()
            return self._results.pop(run)

    def finished(self) -> None:
        with self._cond:
            self._active -= 1
            self._flush()

    def _flush(self) -> None:
        """Evaluate once every active run is waiting (called with the condition held)."""
        if not self._pending or len(self._pending) < self._active or self._error is not None:
            return
        runs = sorted(self._pending)
        try:
            f, g = self._evaluate(runs, np.stack([self._pending[i] for i in runs]))
        except BaseException as exc:
            self._error = exc
            self._cond.notify_all()
            raise
        for j, run in enumerate(runs):
            self._results[run] = (float(f[j]), g[j])
        self._pending.clear()
        self._cond.notify_all()


def _minimise_all(starts: np.ndarray, W: np.ndarray, args: tuple, maxiter: int) -> list:
    """L-BFGS-B from every start (R, k), run r maximising with weights W[r]; the results."""
    bounds = [(-1.0, 1.0)] * starts.shape[1]

    def evaluate(runs, X):
        return _objectives(X, W[runs], *args)

    def lbfgs(fun, x0, fun_args=()):  # noqa: ANN001, ANN202
        return minimize(
            fun,
            x0,
            args=fun_args,
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": maxiter},
        )

    if len(starts) == 1:  # nothing to batch with: no thread
        return [lbfgs(lambda x: tuple(v[0] for v in evaluate([0], x[None])), starts[0])]
    lockstep = _Lockstep(evaluate, len(starts))
    results: list = [None] * len(starts)
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            results[i] = lbfgs(lockstep.objective, starts[i], (i,))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            errors.append(exc)
        finally:
            lockstep.finished()

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(len(starts))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return results


class _Runs:
    """Work arrays of R scipy L-BFGS-B runs (as ``scipy.optimize._lbfgsb_py`` makes them for
    one), row i for run i: the iterates ``x`` (R, k), objectives ``f`` (R,) and gradients
    ``g`` (R, k) are the arrays the evaluation writes into, so a lockstep round makes no
    arrays; ``nit``, ``nfev`` count iterations and evaluations per run."""

    def __init__(self, starts: np.ndarray, m: int = 10) -> None:
        r, n = starts.shape
        self.m = m
        self.x = np.clip(np.array(starts, dtype=np.float64), -1.0, 1.0)
        self.f, self.g = np.zeros(r), np.zeros((r, n))
        self.low, self.up, self.nbd = np.full(n, -1.0), np.full(n, 1.0), np.full(n, 2, np.int32)
        self.wa = np.zeros((r, 2 * m * n + 5 * n + 11 * m * m + 8 * m))
        self.iwa = np.zeros((r, 3 * n), np.int32)
        self.task, self.ln_task = np.zeros((r, 2), np.int32), np.zeros((r, 2), np.int32)
        self.lsave, self.isave = np.zeros((r, 4), np.int32), np.zeros((r, 44), np.int32)
        self.dsave = np.zeros((r, 29))
        self.nit, self.nfev = [0] * r, [0] * r
        self.restart_f = [np.inf] * r
        self.best: list[tuple[np.ndarray, float] | None] = [None] * r
        self.views = [
            (self.x[i], self.g[i], self.wa[i], self.iwa[i], self.task[i], self.lsave[i],
             self.isave[i], self.dsave[i], self.ln_task[i])
            for i in range(r)
        ]  # fmt: skip

    def fresh(self, i: int) -> None:
        """Run i starts again from its x with empty memory (a new setulb state)."""
        for a in (self.wa, self.iwa, self.task, self.ln_task, self.lsave, self.isave, self.dsave):
            a[i] = 0
        self.f[i], self.g[i] = 0.0, 0.0

    def advance(self, i: int, maxiter: int) -> bool:
        """Drive run i until it asks for f and g at x (True) or stops (False); the same
        reverse-communication loop as scipy's ``_minimize_lbfgsb`` (maxls 20, its ftol/gtol)."""
        x, g, wa, iwa, task, lsave, isave, dsave, ln_task = self.views[i]
        m, low, up, nbd, f = self.m, self.low, self.up, self.nbd, float(self.f[i])
        while True:
            _setulb(m, x, low, up, nbd, f, g, _FACTR, _PGTOL, wa, iwa, task, lsave, isave, dsave,
                    20, ln_task)  # fmt: skip
            state = task[0]
            if state == 3:  # wants f and g at x
                return True
            if state != 1:  # converged, or stopped
                return False
            self.nit[i] += 1  # a new iterate
            if self.nit[i] >= maxiter:
                task[0], task[1] = 5, 504

    def restart(self, i: int, maxiter: int) -> bool:
        """Start converged run i again from its x (see ``_lbfgsb_lockstep``); True if it now
        waits for an evaluation."""
        f = float(self.f[i])
        improved = self.restart_f[i] - f > _RESTART_GAIN * max(1.0, abs(f))
        if self.task[i, 0] != 4 or self.nit[i] >= maxiter or not improved:
            return False
        self.best[i], self.restart_f[i] = (self.x[i].copy(), f), f
        self.fresh(i)
        return self.advance(i, maxiter)

    def results(self) -> list[tuple[np.ndarray, float]]:
        """(x, f) of every run; a restarted run never ends worse than where it restarted."""
        out = []
        for i in range(len(self.x)):
            best, f = self.best[i], float(self.f[i])
            out.append(best if best is not None and best[1] < f else (self.x[i].copy(), f))
        return out


_setulb = _lbfgsb.setulb


def _lbfgsb_lockstep(
    starts: np.ndarray, evaluate, maxiter: int, *, warm_restarts: bool = False
) -> _Runs:
    """scipy's L-BFGS-B from every start (R, k), all runs in lockstep: every round, the
    objectives that the waiting runs ask for are computed in one ``evaluate(rows, X, F, G)``
    call (rows: int64 indices of the waiting runs; it writes the objective to minimise into
    F[rows] and its gradient into G[rows], X, F, G being the runs' (R, k), (R,), (R, k)
    arrays). Returns the runs (``results()``: x and f; ``nit``, ``nfev``); without
    ``warm_restarts`` each equals ``minimize(method="L-BFGS-B")`` alone.

    With ``warm_restarts``, a run that stops on its convergence test before ``maxiter``
    iterations is started again from where it stopped (fresh curvature memory), within the
    same ``maxiter`` iterations in all, until a restart no longer improves it: exact gradients
    of this piecewise-smooth objective (E's clipped controls, the penalty's max over the
    separating axes) otherwise often stop on a kink where finite differences, which smooth
    it, carry on."""
    runs = _Runs(starts)
    # setulb's tiny BLAS calls cost ~15× more with a multi-threaded BLAS on a busy machine.
    with _blas_controller().limit(limits=1, user_api="blas"):
        waiting = [i for i in range(len(starts)) if runs.advance(i, maxiter)]
        while waiting:
            evaluate(np.array(waiting, dtype=np.int64), runs.x, runs.f, runs.g)
            still = []
            for i in waiting:
                runs.nfev[i] += 1
                if runs.advance(i, maxiter) or (warm_restarts and runs.restart(i, maxiter)):
                    still.append(i)
            waiting = still
    return runs


@functools.cache
def _blas_controller() -> ThreadpoolController:
    return ThreadpoolController()


_RESTART_GAIN = 1e-6
"""A warm restart that improves the objective by less than this (relative) is the last."""


def _exact_objective(W, args, gradient: str) -> BatchObjective:
    """The compiled objective of runs with weights W (R, d) (see ``_minimise_exact``)."""
    ego_state, env, mean, std, penalty, accel = args
    A = W / std
    offsets = np.sum(A * mean, axis=1)
    if isinstance(env, EnvCar):
        plan = segment_plans(env.state[None], ego_state[None], [env.family], env.params[None])
        return BatchObjective(ego_state, env.state, plan[0], A, offsets, penalty,
                              gradient=gradient, accel=accel)  # fmt: skip
    fixed = np.asarray(env, dtype=float)
    return BatchObjective(ego_state, fixed[0], np.zeros(11), A, offsets, penalty, fixed,
                          gradient=gradient, accel=accel)  # fmt: skip


def _minimise_exact(starts, W, args, maxiter, gradient="adjoint", objective=None, *,
                    compiled: bool = True) -> list:  # fmt: skip
    """L-BFGS-B with exact gradients (compiled rollout, ``gradient`` "adjoint" or "forward")
    from every start (R, k), run r maximising with weights W[r] (R, d); (x, f to minimise)
    of every run. ``compiled`` (adjoint only): the compiled L-BFGS-B
    (``BatchObjective.minimise``), otherwise scipy's driven in lockstep
    (``_lbfgsb_lockstep``); both with warm restarts."""
    objective = objective or _exact_objective(W, args, gradient)
    if compiled:
        X, F, _ = objective.minimise(starts, maxiter)
        return list(zip(X, F, strict=True))
    runs = _lbfgsb_lockstep(starts, objective.minimise_rows, maxiter, warm_restarts=True)
    return runs.results()


EXACT_ITERATIONS = 2
"""The exact planner runs up to this many times ``maxiter`` L-BFGS-B iterations per start
(most finite-difference runs stop at ``maxiter`` unconverged; exact iterations are cheap)."""
METHODS = ("exact", "scipy", "forward", "fd")
"""Planners: "exact" (default: the compiled rollout's reverse-mode adjoint gradients and the
compiled L-BFGS-B, ``rollout.BatchObjective.minimise``, one call per item), "scipy" (the
same gradients, scipy's L-BFGS-B routine driven in lockstep from Python: the previous
default, whose iterates the compiled one reproduces), "forward" (forward-mode tangents with
scipy's routine, the first exact planner) or "fd" (the numpy rollout with central finite
differences, the reference); all but "fd" kept for comparison (``make bench``)."""


def _gradient_and_driver(method: str) -> tuple[str, bool]:
    """(gradient mode, compiled driver) of an exact ``method``."""
    return ("forward", False) if method == "forward" else ("adjoint", method == "exact")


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
    method: str = "exact",
    accel: tuple[float, float] | None = None,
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
        offroad: weight ρ of the feasibility penalty (``rollout.feasibility``: the footprint
            past the outer lane lines less 0.01, heading beyond 20°, separating-axis clearance
            to the environment car below 0.02), e.g. ``OFFROAD_PENALTY`` for rating clips.
        method: "exact" (compiled, adjoint gradients), "forward" (compiled, forward-mode
            gradients) or "fd" (finite differences, the reference); see ``METHODS``.
        accel: bounds of the acceleration controls; None: ``rollout.RATING_ACCEL`` (never
            reverse) for rating clips (``offroad`` > 0), the control box otherwise. The
            optimiser's parameters stay in [−1, 1] (``rollout.physical_controls``), so the
            control box plans exactly as the paper's argmax did.

    With ``offroad`` > 0 each w's plan is its best run that passes
    ``quality.rating_clip_ok`` (the query database's bar), else the best passing plan from
    ``SAFE_ACCELS``, else its best run (the caller checks and replans).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}")
    W = np.array([np.asarray(w, dtype=float) for w in ws])
    ego_state = np.asarray(ego_state, dtype=float)
    if accel is None:
        accel = RATING_ACCEL if offroad > 0 else CONTROL_BOUNDS
    args = (ego_state, env, feature_mean, feature_std, offroad, accel)
    starts = rng.uniform(-1.0, 1.0, size=(len(W), restarts, 2 * INTERVALS))
    starts, W_runs = starts.reshape(-1, 2 * INTERVALS), np.repeat(W, restarts, 0)
    if method == "fd":
        results = [(r.x, r.fun) for r in _minimise_all(starts, W_runs, args, maxiter)]
    else:
        gradient, compiled = _gradient_and_driver(method)
        results = _minimise_exact(starts, W_runs, args, EXACT_ITERATIONS * maxiter, gradient,
                                  compiled=compiled)  # fmt: skip
    runs = [results[j * restarts : (j + 1) * restarts] for j in range(len(W))]
    simulate = _simulator(ego_state, env)
    controls, feasible = _best_controls(runs, simulate, accel, feasible_only=offroad > 0)
    if offroad > 0:
        for j in np.flatnonzero(~feasible):
            controls[j] = _feasible_fallback(runs[j], W[j], args, maxiter, method, simulate)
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


def _feasible_fallback(results, w, args, maxiter, method, simulate) -> np.ndarray:
    """Controls of the best passing plan for w among the runs from ``safe_starts``, those
    starts themselves and ``results``; of the best of them all when none passes."""
    accel = args[-1]
    starts = safe_starts(accel)
    W = np.tile(w, (len(starts), 1))
    if method == "fd":
        extra = [(r.x, r.fun) for r in _minimise_all(starts, W, args, maxiter)]
        start_f = -_rewards(starts, W, *args)
    else:
        gradient, compiled = _gradient_and_driver(method)
        objective = _exact_objective(W, args, gradient)
        extra = _minimise_exact(starts, W, args, maxiter, objective=objective,
                                compiled=compiled)  # fmt: skip
        start_f = -objective(np.arange(len(starts)), starts)[0]
    candidates = [*extra, *zip(starts, start_f, strict=True), *results]
    return _best_controls([candidates], simulate, accel, feasible_only=True)[0][0]


def plan_continuation(
    w: np.ndarray,
    ego_state: np.ndarray,
    env: EnvModel,
    *,
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
    rng: np.random.Generator,
    restarts: int = 5,
    maxiter: int = 100,
    offroad: float = 0.0,
    method: str = "exact",
    accel: tuple[float, float] | None = None,
) -> PlannedSegment:
    """One w of :func:`plan_continuations` (its restarts still run in lockstep)."""
    return plan_continuations(
        [w],
        ego_state,
        env,
        feature_mean=feature_mean,
        feature_std=feature_std,
        rng=rng,
        restarts=restarts,
        maxiter=maxiter,
        offroad=offroad,
        method=method,
        accel=accel,
    )[0]


def _simulator(ego_state: np.ndarray, env: EnvModel):
    """controls (B, INTERVALS, 2) → (ego, env) states (B, STEPS + 1, 4) from ``ego_state``:
    the compiled rollout with E's segment plan computed once (equal to
    ``simulate_continuations`` to ~1e-15), or the numpy ego rollout beside a fixed E."""
    if not isinstance(env, EnvCar):
        return lambda controls: simulate_continuations(controls, ego_state, env)
    plan = segment_plans(env.state[None], ego_state[None], [env.family], env.params[None])[0]
    return lambda controls: simulate_plan(ego_state, env.state, plan, controls)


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
    method: str = "exact",
) -> PlannedSegment:
    """Plan the continuation of query ``query_index``'s q0 demo for w (a validation clip).

    ``db`` is a ``QueryDatabase``; the segment starts at q0's last ego and environment-car
    states, with the query's reactive environment car and the database's scaling.
    """
    start = query_start(db, query_index)
    return _plan_from(db, start, [w], rng, restarts, offroad, method)[0]


def _plan_from(db, start, ws, rng, restarts, offroad, method) -> list[PlannedSegment]:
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
        method=method,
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
    method: str = "exact",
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
    plans = _plan_from(db, start, distinct, rng, restarts, offroad, method)
    return {name: plans[i] for name, i in of.items()}
