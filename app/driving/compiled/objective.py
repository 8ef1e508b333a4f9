"""The planner's objective of a candidate's ten control parameters and its exact gradient
(numba), on the world's per-step kernels (``compiled.world``).

J(u) = w · φ_scaled(ξ(u)) − ρ · feasibility(ξ(u)) and ∂J/∂u, by default by reverse mode
(:func:`_objective_adjoint`: one forward sweep storing the states and E's control Jacobians,
one backward sweep of the adjoint through both cars — the environment car reacts to the ego,
so its states depend on u too), or by forward-mode tangents (:func:`_objective`, 10
directions, the cross-check); checked against each other and against finite differences in
tests (tests/driving/test_adjoint.py). :func:`_minimise_rows` and :func:`_eval_min` are the
minimisation form (−J, −∂J/∂u) the L-BFGS-B drivers ask for.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from app.driving.compiled.world import (
    _K,
    _env_control,
    _euler,
    _owned,
    _state_value,
    _trig,
    accel_map,
)
from app.driving.dynamics import CONTROL_BOUNDS, DT, STEPS, STEPS_PER_INTERVAL

_FAST = {"contract"}
"""LLVM fast-math flags of the two objective kernels: only ``contract`` (fused multiply-add),
about 20-25 % off a rating item (2026-12-18, interleaved runs on one core: 92-109 ms against
127-143 ms strict on a quiet host, 110-118 against 139-147 ms with the other core busy).
Not ``reassoc``: with reassociation (as until 2026-12-17, with ``nsz`` and ``arcp``) a
planner process planned other clips than the server for the same rating item (CI,
2026-12-17; with an empty numba cache about three in four of 40 items differed).
Reassociation lets LLVM reorder sums (one way for the order to change at run time: a
vectorised loop split into a scalar prologue and a vector body by the arrays' alignment;
the exact cause was not pinned down), and a 200-iteration L-BFGS-B run turns a last bit into
another local optimum. Without it (``contract`` alone, or with ``nsz`` and ``arcp``, both
tried with an empty cache) the server and a planner process plan every item bit for bit the
same, compiled or loaded from the cache (tests/web/test_background_planning.py). Every
kernel uses numpy's error model (no zero-division checks: no divisor in them can be 0)."""


_W_ROWS = 18


def _workspace() -> np.ndarray:
    """Scratch of :func:`_objective` (one per thread of work)."""
    return np.zeros((_W_ROWS, max(8, _K)))


@njit(cache=True, error_model="numpy")
def _objective(u, ego0, env0, p, env_fixed, A, offset, rho, acc, grad_out, W):
    """J(u) = mean_t [Σ_k A_k ψ_k − ρ·feasibility](state t) − offset, and ∂J/∂u (K,) into
    grad_out, by forward-mode tangents through both cars.

    u: (K,) controls (steer, accel per interval); ego0, env0: (4,) starts; p: (11,) plan;
    env_fixed: (T, 4) environment states to use instead of the reactive car, or (0, 4);
    A: (5,) = w / std; offset = A · mean; acc: (2,) = (a0, a1), the ego's acceleration is
    a0 + a1·u_a (:func:`accel_map`); W: :func:`_workspace`.
    """
    z, gz, gsep, cs = W[0, :8], W[1, :8], W[2, :8], W[17, :4]
    J, T = W[3:5, :8], W[5:13, :_K]
    e, n, ctl = W[13, :4], W[14, :4], W[15:17, :_K]
    reactive = env_fixed.shape[0] == 0
    e[:] = ego0
    n[:] = env0 if reactive else env_fixed[0]
    T[:] = 0.0
    grad_out[:] = 0.0
    total = 0.0
    for t in range(STEPS + 1):
        for i in range(4):
            z[i] = n[i]
            z[4 + i] = e[i]
        _trig(z, cs)
        total += _state_value(A, rho, z, cs, gz, gsep)
        for j in range(8):
            if gz[j] != 0.0:
                for k in range(_K):
                    grad_out[k] += gz[j] * T[j, k]
        if t == STEPS:
            break
        iv = t // STEPS_PER_INTERVAL
        us, ua = u[2 * iv], acc[0] + acc[1] * u[2 * iv + 1]
        if reactive:
            steer, accel = _env_control(p, z, cs, True, J)
            # E's control tangents first: the state tangents below are updated in place.
            for k in range(_K):
                d_steer, d_accel = 0.0, 0.0
                for j in range(8):
                    d_steer += J[0, j] * T[j, k]
                    d_accel += J[1, j] * T[j, k]
                ctl[0, k], ctl[1, k] = d_steer, d_accel
            _tangent_step(T, 0, cs[0], cs[1], n[3], steer, ctl)
            _euler(z[:4], cs[0], cs[1], steer, accel, n)
        else:
            n[:] = env_fixed[t + 1]
        ctl[:] = 0.0
        ctl[0, 2 * iv] = 1.0
        ctl[1, 2 * iv + 1] = acc[1]
        _tangent_step(T, 4, cs[2], cs[3], e[3], us, ctl)
        _euler(z[4:], cs[2], cs[3], us, ua, e)
    inv = 1.0 / (STEPS + 1)
    for k in range(_K):
        grad_out[k] *= inv
    return total * inv - offset


@njit(cache=True, error_model="numpy", inline="always")
def _tangent_step(T, off, c, s, v, steer, ctl):
    """Tangents (rows off..off+3 of T) through one Euler step of a car at heading th, speed v
    under ``steer`` (c, s = cos θ, sin θ); ctl (2, K) are the tangents of (steer, accel)."""
    for k in range(T.shape[1]):
        dth, dv = T[off + 2, k], T[off + 3, k]
        T[off, k] += DT * (dv * c - v * s * dth)
        T[off + 1, k] += DT * (dv * s + v * c * dth)
        T[off + 2, k] += DT * (dv * steer + v * ctl[0, k])
        T[off + 3, k] += DT * (ctl[1, k] - dv)


class AdjointWorkspace:
    """Scratch of :func:`_objective_adjoint` (one per thread of work): per step the states
    ``Z`` (T, 8), cos/sin ``CS`` (T, 4), per-state gradients ``G`` (T, 8), E's control
    Jacobians ``JE`` (T, 2, 8) and steer ``ST`` (T,), and ``V`` (3, 8) for the adjoints."""

    def __init__(self) -> None:
        n = STEPS + 1
        self.Z, self.CS, self.G = np.zeros((n, 8)), np.zeros((n, 4)), np.zeros((n, 8))
        self.JE, self.ST, self.V = np.zeros((n, 2, 8)), np.zeros(n), np.zeros((3, 8))

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The arrays in :func:`_objective_adjoint`'s order."""
        return self.Z, self.CS, self.G, self.JE, self.ST, self.V


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _objective_adjoint(u, ego0, env0, p, env_fixed, A, offset, rho, acc, grad_out, Z, CS, G, JE,
                       ST, V):  # fmt: skip
    """J(u) as :func:`_objective` and ∂J/∂u (K,) into grad_out by reverse mode: a forward
    sweep stores every step's states, the per-state gradient ∂ℓ/∂z and E's control Jacobian
    ∂(steer, accel)/∂z; one backward sweep through the 50 Euler steps of both cars carries
    the adjoint λ_t = ∂J/∂z_t (8,) and accumulates ∂J/∂u.

    With z_{t+1} = f(z_t, u) and J = (1/(T+1)) Σ_t ℓ(z_t) − offset:
    λ_T = ∇ℓ(z_T)/(T+1); λ_t = ∇ℓ(z_t)/(T+1) + (∂f/∂z_t)ᵀ λ_{t+1};
    ∂J/∂u += (∂f/∂u)ᵀ λ_{t+1}, where ∂f/∂z_t includes E's reaction through its control
    law (the Jacobian ``_env_control`` returns). Non-smooth points (clips, max, |·| exactly at
    the kink) take the same one-sided derivative as the forward mode, so both agree there too.
    Z, CS, G, JE, ST, V: :class:`AdjointWorkspace`.
    """
    gsep, lam = V[0], V[1]
    reactive = env_fixed.shape[0] == 0
    for i in range(4):
        Z[0, i] = env0[i] if reactive else env_fixed[0, i]
        Z[0, 4 + i] = ego0[i]
    total = 0.0
    for t in range(STEPS + 1):
        z, cs = Z[t], CS[t]
        _trig(z, cs)
        total += _state_value(A, rho, z, cs, G[t], gsep)
        if t == STEPS:
            break
        iv = t // STEPS_PER_INTERVAL
        nxt = Z[t + 1]
        if reactive:
            steer, accel = _env_control(p, z, cs, True, JE[t])
            ST[t] = steer
            _euler(z[:4], cs[0], cs[1], steer, accel, nxt[:4])
        else:
            for i in range(4):
                nxt[i] = env_fixed[t + 1, i]
        _euler(z[4:], cs[2], cs[3], u[2 * iv], acc[0] + acc[1] * u[2 * iv + 1], nxt[4:])
    inv = 1.0 / (STEPS + 1)
    grad_out[:] = 0.0
    l0, l1, l2, l3 = G[STEPS, 0] * inv, G[STEPS, 1] * inv, G[STEPS, 2] * inv, G[STEPS, 3] * inv
    l4, l5, l6, l7 = G[STEPS, 4] * inv, G[STEPS, 5] * inv, G[STEPS, 6] * inv, G[STEPS, 7] * inv
    for t in range(STEPS - 1, -1, -1):
        iv = t // STEPS_PER_INTERVAL
        # Ego: x' = x + DT v c, y' = y + DT v s, θ' = θ + DT v u_s, v' = v + DT (u_a − v).
        c, s, v, us = CS[t, 2], CS[t, 3], Z[t, 7], u[2 * iv]
        grad_out[2 * iv] += DT * v * l6
        grad_out[2 * iv + 1] += DT * acc[1] * l7
        m4, m5 = l4, l5
        m6 = l6 + DT * v * (c * l5 - s * l4)
        m7 = (1.0 - DT) * l7 + DT * (c * l4 + s * l5 + us * l6)
        if reactive:
            c, s, v, steer = CS[t, 0], CS[t, 1], Z[t, 3], ST[t]
            m0, m1 = l0, l1
            m2 = l2 + DT * v * (c * l1 - s * l0)
            m3 = (1.0 - DT) * l3 + DT * (c * l0 + s * l1 + steer * l2)
            a_s, a_a = DT * v * l2, DT * l3  # adjoints of E's steer and accel
            Jt = JE[t]
            m0 += a_s * Jt[0, 0] + a_a * Jt[1, 0]
            m1 += a_s * Jt[0, 1] + a_a * Jt[1, 1]
            m2 += a_s * Jt[0, 2] + a_a * Jt[1, 2]
            m3 += a_s * Jt[0, 3] + a_a * Jt[1, 3]
            m4 += a_s * Jt[0, 4] + a_a * Jt[1, 4]
            m5 += a_s * Jt[0, 5] + a_a * Jt[1, 5]
            m6 += a_s * Jt[0, 6] + a_a * Jt[1, 6]
            m7 += a_s * Jt[0, 7] + a_a * Jt[1, 7]
        else:  # a fixed E does not depend on u
            m0, m1, m2, m3 = 0.0, 0.0, 0.0, 0.0
        g = G[t]
        l0, l1, l2, l3 = m0 + g[0] * inv, m1 + g[1] * inv, m2 + g[2] * inv, m3 + g[3] * inv
        l4, l5, l6, l7 = m4 + g[4] * inv, m5 + g[5] * inv, m6 + g[6] * inv, m7 + g[7] * inv
    lam[0], lam[1], lam[2], lam[3], lam[4], lam[5], lam[6], lam[7] = l0, l1, l2, l3, l4, l5, l6, l7
    return total * inv - offset


GRADIENTS = ("adjoint", "forward")
"""How :class:`BatchObjective` differentiates: reverse mode (one backward sweep; default)
or forward-mode tangents (10 directions; kept for comparison and as a cross-check)."""


def objective_and_gradient(
    u: np.ndarray,
    ego0: np.ndarray,
    env0: np.ndarray,
    plan: np.ndarray,
    w_scaled: np.ndarray,
    offset: float,
    rho: float,
    env_fixed: np.ndarray | None = None,
    gradient: str = "adjoint",
    accel: tuple[float, float] = CONTROL_BOUNDS,
) -> tuple[float, np.ndarray]:
    """The planner's objective J(u) and its exact gradient (K,) for one candidate.

    J(u) = w·(φ(ξ(u)) − mean)/std − ρ·mean_t feasibility(ξ_t) with ``w_scaled`` = w/std (5,),
    ``offset`` = w_scaled·mean; u (K,) controls, ego0/env0 (4,), plan (11,) from
    :func:`segment_plans`; ``env_fixed`` (STEPS + 1, 4) replaces the reactive car;
    ``gradient``: "adjoint" (reverse mode) or "forward" (tangents), see ``GRADIENTS``;
    ``accel``: the bounds the acceleration parameters u_a ∈ [−1, 1] are mapped onto
    (:func:`accel_map`).
    """
    if gradient not in GRADIENTS:
        raise ValueError(f"gradient must be one of {GRADIENTS}")
    grad = np.empty(_K)
    fixed = np.zeros((0, 4)) if env_fixed is None else _owned(env_fixed)
    args = (
        _owned(u), _owned(ego0), _owned(env0), _owned(plan), fixed, _owned(w_scaled),
        float(offset), float(rho), accel_map(accel), grad,
    )  # fmt: skip
    if gradient == "adjoint":
        value = _objective_adjoint(*args, *AdjointWorkspace().arrays())
    else:
        value = _objective(*args, _workspace())
    return value, grad


@njit(cache=True, error_model="numpy")
def _minimise_rows(rows, X, ego0, env0, p, env_fixed, A, offsets, rho, acc, F, G, adjoint, W, Z,
                   CS, GZ, JE, ST, V):  # fmt: skip
    """F[r] = −J(X[r]), G[r] = −∂J/∂u for the rows ``rows``, row r with weights A[r]: the
    minimisation form L-BFGS-B wants, written in place (no arrays made per call)."""
    for r in rows:
        if adjoint:
            f = _objective_adjoint(X[r], ego0, env0, p, env_fixed, A[r], offsets[r], rho, acc,
                                   G[r], Z, CS, GZ, JE, ST, V)  # fmt: skip
        else:
            f = _objective(X[r], ego0, env0, p, env_fixed, A[r], offsets[r], rho, acc, G[r], W)
        F[r] = -f
        for k in range(G.shape[1]):
            G[r, k] = -G[r, k]


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _eval_min(x, ego0, env0, p, env_fixed, a, offset, rho, acc, g, Z, CS, GZ, JE, ST, V):
    """F = −J(x) and g = −∂J/∂x (the minimisation form) by the adjoint."""
    f = -_objective_adjoint(x, ego0, env0, p, env_fixed, a, offset, rho, acc, g, Z, CS, GZ, JE,
                            ST, V)  # fmt: skip
    for k in range(g.shape[0]):
        g[k] = -g[k]
    return f
