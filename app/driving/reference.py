"""Reference planners and scoring, for tests and ``scripts/bench_planner.py`` only.

A labelled reference, not a production path: the study server plans with
``app.driving.planner`` (the compiled adjoint and the compiled L-BFGS-B), and no module of
``app/`` imports this one (a test checks). What is here is what the production planner
replaced, kept to check it against and to measure it by:

- "fd": the numpy world (``dynamics.rollout`` + ``scenarios.env_segment``) with central
  finite differences, all 2·10 + 1 rollouts in one vectorised batch, runs in lockstep threads
  of ``scipy.optimize.minimize`` (:func:`_minimise_all`; the planner the issue-13 work started
  from);
- "scipy": the compiled adjoint objective under scipy's L-BFGS-B routine driven in reverse
  communication, all runs in lockstep (:func:`_lbfgsb_lockstep`; the previous default, whose
  iterates the compiled L-BFGS-B reproduces);
- "forward": the same driver on forward-mode tangents (the first exact planner);
- "exact": the production optimiser itself (``planner.COMPILED``), for comparisons;
- :func:`feasibility` (the per-state penalty of whole trajectories) and
  :func:`continuation_rewards` (w · φ_scaled of the numpy world) to score plans with.

:func:`plan_validation` is the planner's with a ``method`` (one of ``METHODS``): each method
is an optimiser (:func:`optimiser`) plugged into the production planner's functions
(``optimiser=``), so the starts, the choice of the best run and the rating clips' fallback
are the production's.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Mapping

import numpy as np
from numba import njit
from scipy.optimize import _lbfgsb, minimize
from threadpoolctl import ThreadpoolController

from app.driving import planner
from app.driving.compiled.batch import BatchObjective
from app.driving.compiled.world import _feasibility, _trig, physical_controls
from app.driving.dynamics import rollout
from app.driving.features import raw_features, scale_features
from app.driving.planner import COMPILED, CompiledLBFGSB, EnvCar, EnvModel, PlannedSegment
from app.driving.scenarios import env_segment

_FACTR = 2.2204460492503131e-09 / np.finfo(float).eps
_PGTOL = 1e-5
"""scipy L-BFGS-B's default ftol (as factr) and gtol, which ``minimize`` passes."""
FD_STEP = 1e-6
"""Central finite-difference step on the controls."""


def simulate_continuations(
    controls: np.ndarray, ego_state: np.ndarray, env: EnvModel
) -> tuple[np.ndarray, np.ndarray]:
    """Ego and environment states, each (B, STEPS + 1, 4), for controls (B, INTERVALS, 2), by
    the numpy world (``dynamics.rollout``, ``scenarios.env_segment``)."""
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


def feasibility(ego: np.ndarray, env: np.ndarray) -> np.ndarray:
    """Mean over states of the feasibility penalty (road edges, heading, overlap): (...,).

    ego, env: (..., T, 4) states. The compiled per-state penalty, for the finite-difference
    reference and to score plans in tests.
    """
    ego, env = np.broadcast_arrays(np.asarray(ego, float), np.asarray(env, float))
    flat_e, flat_n = ego.reshape(-1, 4), env.reshape(-1, 4)
    out = np.empty(len(flat_e))
    _feasibility_rows(np.ascontiguousarray(flat_e), np.ascontiguousarray(flat_n), out)
    return out.reshape(ego.shape[:-1]).mean(axis=-1)


@njit(cache=True, error_model="numpy")
def _feasibility_rows(ego, env, out):
    z, g, gsep, cs = np.empty(8), np.empty(8), np.empty(8), np.empty(4)
    for i in range(len(ego)):
        z[:4] = env[i]
        z[4:] = ego[i]
        _trig(z, cs)
        out[i] = _feasibility(z, cs, g, 1.0, gsep)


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


class ScipyLockstep(CompiledLBFGSB):
    """scipy's L-BFGS-B routine driven in lockstep (:func:`_lbfgsb_lockstep`, warm restarts)
    on the compiled objective by ``gradient``: "adjoint" (method "scipy") or "forward"
    (method "forward")."""

    def __init__(self, gradient: str) -> None:
        self.gradient = gradient

    def objective(self, W: np.ndarray, args: tuple) -> BatchObjective:
        return planner.batch_objective(W, args, gradient=self.gradient)

    def runs(self, starts: np.ndarray, W: np.ndarray, args: tuple, maxiter: int) -> list:
        objective = self.objective(W, args)
        return _lbfgsb_lockstep(starts, objective.minimise_rows, maxiter,
                                warm_restarts=True).results()  # fmt: skip


class FiniteDifferences:
    """The numpy world with central finite differences, runs in lockstep threads of
    ``scipy.optimize.minimize`` (:func:`_minimise_all`), ``maxiter`` iterations per start."""

    iterations = 1

    def runs(self, starts: np.ndarray, W: np.ndarray, args: tuple, maxiter: int) -> list:
        return [(r.x, r.fun) for r in _minimise_all(starts, W, args, maxiter)]

    def values(self, points: np.ndarray, W: np.ndarray, args: tuple) -> np.ndarray:
        return -_rewards(points, W, *args)


OPTIMISERS = {
    "exact": COMPILED,
    "scipy": ScipyLockstep("adjoint"),
    "forward": ScipyLockstep("forward"),
    "fd": FiniteDifferences(),
}
METHODS = tuple(OPTIMISERS)
"""Planners: "exact" (production: the compiled adjoint and the compiled L-BFGS-B), "scipy",
"forward" and "fd" (see the module's docstring); compared by ``make bench``."""


def optimiser(method: str) -> planner.Optimiser:
    """The optimiser of a planner ``method`` (one of ``METHODS``)."""
    if method not in OPTIMISERS:
        raise ValueError(f"method must be one of {METHODS}")
    return OPTIMISERS[method]


def plan_validation(
    db, query_index: int, weights: Mapping[str, np.ndarray], rng: np.random.Generator, *,
    method: str = "exact", **options: object,
) -> dict[str, PlannedSegment]:  # fmt: skip
    """``planner.plan_validation`` by the planner ``method`` (same ``options``)."""
    return planner.plan_validation(db, query_index, weights, rng, optimiser=optimiser(method),
                                   **options)  # fmt: skip
