"""The planner's objective over a batch of runs from one start, and its compiled minimisation:
the one object the planner calls (above both ``compiled.objective`` and ``compiled.lbfgsb``).
"""

from __future__ import annotations

import numpy as np

from app.driving.compiled.lbfgsb import _bfgsb
from app.driving.compiled.objective import (
    GRADIENTS,
    AdjointWorkspace,
    _minimise_rows,
    _workspace,
)
from app.driving.compiled.world import _owned, accel_map
from app.driving.dynamics import CONTROL_BOUNDS


class BatchObjective:
    """J and ∂J/∂u (see :func:`objective_and_gradient`) of a batch of candidates from one
    start, row b scored with its own weights; one compiled call per batch.

    Args:
        ego0, env0: (4,) start states; plan: (11,) from :func:`segment_plans`;
        w_scaled: (R, 5) = w / std per run; offsets: (R,) = w_scaled · mean; rho: feasibility
        weight; env_fixed: (STEPS + 1, 4) states replacing the reactive car, or None;
        gradient: one of ``GRADIENTS``; accel: the acceleration bounds the parameters
        u_a ∈ [−1, 1] stand for (:func:`accel_map`; rating clips: ``RATING_ACCEL``).
    """

    def __init__(
        self,
        ego0: np.ndarray,
        env0: np.ndarray,
        plan: np.ndarray,
        w_scaled: np.ndarray,
        offsets: np.ndarray,
        rho: float,
        env_fixed: np.ndarray | None = None,
        gradient: str = "adjoint",
        accel: tuple[float, float] = CONTROL_BOUNDS,
    ) -> None:
        if gradient not in GRADIENTS:
            raise ValueError(f"gradient must be one of {GRADIENTS}")
        self._args = (
            _owned(ego0),
            _owned(env0),
            _owned(plan),
            np.zeros((0, 4)) if env_fixed is None else _owned(env_fixed),
        )
        self._A = _owned(w_scaled)
        self._offsets = _owned(offsets)
        self._rho = float(rho)
        self._acc = accel_map(accel)
        self._adjoint = gradient == "adjoint"
        self._W = _workspace()
        self._scratch = (self._W, *AdjointWorkspace().arrays())

    def __call__(self, runs: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J (B,), ∂J/∂u (B, K)) at controls X (B, K) for runs ``runs`` (B,) (weight rows)."""
        X = _owned(X)
        F, G = np.empty(len(X)), np.empty(X.shape)
        A, offsets = self._A[runs], self._offsets[runs]
        _minimise_rows(np.arange(len(X)), X, *self._args, A, offsets, self._rho, self._acc, F, G,
                       self._adjoint, *self._scratch)  # fmt: skip
        return -F, -G

    def minimise(
        self,
        X0: np.ndarray,
        maxiter: int,
        *,
        memory: int = 10,
        ftol: float = 2.2e-9,
        pgtol: float = 1e-5,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Minimise −J of run r (weight row r) from X0[r] (R, K) over [−1, 1]^K, all runs in
        one compiled call (:func:`_bfgsb`, L-BFGS-B with scipy's defaults: memory 10, ftol,
        pgtol): (x (R, K), −J (R,), (iterations, evaluations) (R, 2))."""
        X0 = _owned(X0)
        X, F, stats = np.empty(X0.shape), np.empty(len(X0)), np.zeros((len(X0), 2), np.int64)
        _bfgsb(X0, int(maxiter), int(memory), float(ftol), float(pgtol), *self._args, self._A,
               self._offsets, self._rho, self._acc, X, F, stats, *self._scratch[1:])  # fmt: skip
        return X, F, stats

    def minimise_rows(self, rows: np.ndarray, X: np.ndarray, F: np.ndarray, G: np.ndarray) -> None:
        """F[r] = −J(X[r]) and G[r] = −∂J/∂u there, for the rows ``rows`` (int64) of X (R, K),
        row r scored with run r's weights; in place (the lockstep L-BFGS-B's evaluation)."""
        _minimise_rows(rows, X, *self._args, self._A, self._offsets, self._rho, self._acc, F, G,
                       self._adjoint, *self._scratch)  # fmt: skip
