"""Compiled (numba) rollout of the ego car and the reactive environment car, with exact gradients.

All on the same per-step code:

- :func:`simulate_segments` — ego ``dynamics.rollout`` plus ``scenarios.env_segment`` for a
  batch of segments, equal to the numpy pair to ~1e-12 (a test calls the live functions);
  :func:`simulate_plan` the same from one start with E's plan known;
- :func:`objective_and_gradient` — the planner's objective of a candidate's ten control
  parameters, J(u) = w · φ_scaled(ξ(u)) − ρ · feasibility(ξ(u)), and its exact gradient,
  by default by reverse mode (:func:`_objective_adjoint`: one forward sweep storing the states
  and E's control Jacobians, one backward sweep of the adjoint through both cars — the
  environment car reacts to the ego, so its states depend on u too), or by forward-mode
  tangents (:func:`_objective`, 10 directions); checked against each other and against
  finite differences in tests (tests/driving/test_adjoint.py);
- :class:`BatchObjective` — J and ∂J/∂u of the rows an L-BFGS-B round asks for, in one
  compiled call, written in place (scipy's routine in lockstep), and ``minimise``: the whole
  minimisation of every run in one compiled call (:func:`_bfgsb`, L-BFGS-B with the
  Moré–Thuente line search; see docs/driving.md, "Planner").

The environment car's law is mirrored from ``scenarios.env_segment`` (its constants are read
from that module and its per-segment constants come from ``scenarios._segment_plan``); a test
checks the two are equal on random inputs of every family, so a change of the law is caught.
State order everywhere: (x, y, θ, v). Inside the kernels an 8-vector z = (E_x, E_y, E_θ, E_v,
x, y, θ, v) holds the environment car's and the ego's state at one step.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.driving import quality as _quality
from app.driving import scenarios as _sc
from app.driving.dynamics import (
    ASPHALT_HALF_WIDTH,
    CAR_LENGTH,
    CAR_WIDTH,
    CONTROL_BOUNDS,
    DT,
    INTERVALS,
    LANE_CENTRES,
    LANE_WIDTH,
    ROAD_EDGES,
    STEPS,
    STEPS_PER_INTERVAL,
)
from app.driving.features import PROXIMITY_ACROSS, PROXIMITY_ALONG, SIGMA

PLAN_FIELDS = (
    "x_from", "x_to", "from_ego", "to_ego", "x_own", "follow", "yields", "latch", "gap",
    "speed", "after",
)  # fmt: skip
"""Columns of :func:`segment_plans` (the fields of ``scenarios._SegmentPlan``)."""

# Feasibility of rating clips (DESIGN.md 2; issue 10 item 5), all per state.
ROAD_SOFT = ASPHALT_HALF_WIDTH - 0.01
"""The road penalty starts when the ego's footprint reaches this |x|: 0.01 inside the outer
lane lines, where a rating clip leaves the asphalt (``quality.rating_clip_checks``: the query
database's bar; until 2026-12-25 the road edges, so a positive road-boundary weight parked the
car on the shoulder)."""
HEADING_SOFT = math.radians(20.0)
"""|θ − π/2| beyond which the heading penalty starts, 5° inside the checks' 25°."""
SEPARATION_SOFT = 0.02
"""Separating-axis clearance (road units) between the two footprints below which the overlap
penalty starts, twice the checks' 0.01 footprint gap (the separating-axis clearance is at most
the gap); the footprints overlap at clearance ≤ 0 (``dynamics.in_collision``)."""
HUBER = 0.25
PENALTY_SCALES = (0.01, 0.05, 0.01)
"""Violations are measured in these units (road, rad, road): r = violation / scale and the
penalty is Σ r² + Huber_δ(r) (see ``_hinge``)."""

_L = LANE_WIDTH
_ROAD = np.array(ROAD_EDGES, dtype=float)
_LANES = np.array(LANE_CENTRES, dtype=float)
_HL, _HW = CAR_LENGTH / 2, CAR_WIDTH / 2
_SIG2 = 2 * SIGMA**2
_K_X, _K_TH, _K_V, _K_P = _sc.K_X, _sc.K_THETA, _sc.K_V, _sc.K_P
_Y_INTENT, _Y_AHEAD, _MIN_GAP = _sc.YIELD_INTENT, _sc.YIELD_AHEAD, _sc.MIN_FOLLOW_GAP
_HALF_PI = math.pi / 2
_K = 2 * INTERVALS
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


RATING_ACCEL = (0.0, 1.0)
"""Acceleration bounds of rating clips: u_a ≥ 0 keeps v ≥ 0 from any v ≥ 0 (v' = u_a − v, so
Euler's v_{t+1} = (1 − DT) v_t + DT u_a), so a planned clip never reverses, whatever w's
speed weight; friction alone still brakes (v halves in ~0.7 s)."""


def accel_map(bounds: tuple[float, float]) -> np.ndarray:
    """(a0, a1) with a0 + a1·u ∈ [lo, hi] for u ∈ [−1, 1]: the planner's acceleration
    parameter u_a (the optimiser's box is [−1, 1]) mapped onto ``bounds`` (lo, hi). For the
    control box itself, (0, 1): the identity, bit for bit."""
    lo, hi = (float(b) for b in bounds)
    if not CONTROL_BOUNDS[0] <= lo < hi <= CONTROL_BOUNDS[1]:
        raise ValueError(f"acceleration bounds must satisfy {CONTROL_BOUNDS[0]} <= lo < hi <= "
                         f"{CONTROL_BOUNDS[1]}, got {bounds}")  # fmt: skip
    return np.array([(lo + hi) / 2, (hi - lo) / 2])


def physical_controls(X: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """Controls (..., INTERVALS, 2) of optimiser parameters X (..., 2·INTERVALS) in [−1, 1]
    (clipped), the acceleration mapped onto ``bounds`` (:func:`accel_map`)."""
    a0, a1 = accel_map(bounds)
    out = np.clip(np.asarray(X, dtype=float), -1.0, 1.0).reshape(*np.shape(X)[:-1], INTERVALS, 2)
    out[..., 1] = a0 + a1 * out[..., 1]
    return out


def parameters_of(controls: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """Optimiser parameters (..., 2·INTERVALS) of controls (..., INTERVALS, 2): the inverse of
    :func:`physical_controls` (accelerations outside ``bounds`` are clipped into them)."""
    a0, a1 = accel_map(bounds)
    out = np.array(controls, dtype=float)
    out[..., 1] = (np.clip(out[..., 1], *bounds) - a0) / a1
    return out.reshape(*out.shape[:-2], 2 * INTERVALS)


def _owned(a: object) -> np.ndarray:
    """A writeable C-contiguous float copy of ``a`` (the one array type the objective kernels
    are compiled for; see ``_FAST``)."""
    return np.array(a, dtype=float, order="C", copy=True)


def segment_plans(
    env0: np.ndarray, ego0: np.ndarray, family: np.ndarray, params: np.ndarray
) -> np.ndarray:
    """The environment car's per-segment constants, (M, len(PLAN_FIELDS)) floats.

    Computed by ``scenarios._segment_plan`` itself, so lane choices stay the live ones.
    Args are (M, 4), (M, 4), (M,), (M, 4) as for ``scenarios.env_segment``.
    """
    plan = _sc._segment_plan(
        np.asarray(env0, dtype=float),
        np.asarray(ego0, dtype=float),
        np.asarray(family),
        np.asarray(params, dtype=float),
    )
    return np.stack([np.asarray(getattr(plan, f), dtype=float) for f in PLAN_FIELDS], axis=-1)


@njit(cache=True, error_model="numpy", inline="always")
def _sig(z):
    # = 0.5·(1 + tanh(z/2)) as scenarios._sigmoid (to rounding); exp is ~3× cheaper here.
    return 1.0 / (1.0 + math.exp(-z))


@njit(cache=True, error_model="numpy", inline="always")
def _clip(a, lo, hi):
    return min(max(a, lo), hi)


@njit(cache=True, error_model="numpy", inline="always")
def _comb(a, u, b, v):
    """a·u + b·v for 4-tuples u, v of partial derivatives."""
    return (a * u[0] + b * v[0], a * u[1] + b * v[1], a * u[2] + b * v[2], a * u[3] + b * v[3])


@njit(cache=True, error_model="numpy", inline="always")  # inlined: ~25% faster rollouts
def _env_control(p, z, cs, grad, J):
    """The environment car's (steer, accel) at one step (``scenarios.env_segment``'s law).

    p: (11,) plan (``PLAN_FIELDS``); z: (8,) states (E, ego); cs: (4,) cos, sin of E_θ and θ.
    With ``grad``, J (2, 8) receives
    ∂(steer, accel)/∂z (one-sided where a clip or max is exactly at its kink). Inside, partial
    derivatives are 4-tuples over the directions the law depends on through the ego:
    (E_x − x, E_y − y, x, v·sin θ); E_x, E_θ and E_v enter directly at the end.
    """
    x_from, x_to, from_ego, to_ego, x_own = p[0], p[1], p[2], p[3], p[4]
    pfollow, yields, latch, gap, speed, after = p[5], p[6], p[7], p[8], p[9], p[10]
    ex, ey, eth, ev, gx, gy, gv = z[0], z[1], z[2], z[3], z[4], z[5], z[7]
    lane_x = _clip(gx, -_L, _L)
    s = _sig((ey - gy - gap) / 0.04)
    dxe = ex - gx
    m2 = _sig((0.08 - abs(dxe)) / 0.01)
    merged = max(s, m2)
    s_lat = s + latch * (merged - s)
    start = lane_x if from_ego > 0.5 else x_from
    end = lane_x if to_ego > 0.5 else x_to
    x_t = start + s_lat * (end - start)
    fwd = gv * cs[3]
    vf_raw = fwd + _K_P * (gy - gap - ey)
    vf = _clip(vf_raw, 0.0, speed)
    di = gx - x_own
    # Sigmoids whose factor is exactly 0 are skipped (same value and derivative, up to the
    # sign of a zero): the yield terms when the plan does not yield, the closeness terms
    # when E is not above its safe speed.
    intent, na, follow = 0.0, 0.0, pfollow
    if yields != 0.0:
        intent = _sig((_Y_INTENT - abs(di)) / 0.01)
        na = _sig((_Y_AHEAD - (ey - gy)) / 0.05)
        follow = pfollow + yields * intent * na
    vt0 = speed + merged * (after - speed)
    vt = vt0 + follow * (vf - vt0)
    vs_raw = fwd + _K_P * (gy - ey - _MIN_GAP)
    vsafe = max(vs_raw, 0.0)
    excess = max(vt - vsafe, 0.0)
    c1, c2, close = 0.0, 0.0, 0.0
    if excess != 0.0:
        c1 = _sig((0.12 - abs(dxe)) / 0.02)
        c2 = _sig((gy - ey) / 0.02)
        close = c1 * c2
    v_target = vt - close * excess
    v_eff = max(ev, 0.3)
    r = _K_X * (x_t - ex) / v_eff
    rc = _clip(r, -0.5, 0.5)
    q = _K_TH * ((_HALF_PI - rc) - eth) / v_eff
    steer = _clip(q, -1.0, 1.0)
    a_raw = v_target + _K_V * (v_target - ev)
    accel = _clip(a_raw, -1.0, 1.0)
    if not grad:
        return steer, accel
    # Directions (Δx, Δy, x, fwd) to z = (E_x, E_y, E_θ, E_v, x, y, θ, v).
    cth, sth = cs[2], cs[3]
    kr = _K_X / v_eff if -0.5 < r < 0.5 else 0.0
    kv = 1.0 if ev > 0.3 else 0.0
    ks = _K_TH / v_eff if -1.0 < q < 1.0 else 0.0
    ka = 1.0 + _K_V if -1.0 < a_raw < 1.0 else 0.0
    J[:, :] = 0.0
    if ks == 0.0 and ka == 0.0:  # both controls clipped: no dependence on z
        return steer, accel
    sgn = 1.0 if dxe > 0 else (-1.0 if dxe < 0 else 0.0)
    zero = (0.0, 0.0, 0.0, 0.0)
    ds = (0.0, s * (1 - s) / 0.04, 0.0, 0.0)
    dm2 = (-sgn * m2 * (1 - m2) / 0.01, 0.0, 0.0, 0.0)
    dmer = ds if s >= m2 else dm2
    if ks != 0.0:  # steer = clip(K_θ (π/2 − clip(K_X (x* − E_x)/v_eff) − E_θ)/v_eff)
        dlane = (0.0, 0.0, 1.0, 0.0) if -_L < gx < _L else zero
        dstart = dlane if from_ego > 0.5 else zero
        dend = dlane if to_ego > 0.5 else zero
        dslat = _comb(1.0 - latch, ds, latch, dmer)
        dxt = _comb(end - start, dslat, 1.0 - s_lat, dstart)
        dxt = _comb(1.0, dxt, s_lat, dend)
        _jacobian_row(J, 0, -ks * kr, dxt, gv, cth, sth)
        # Direct terms: r = K_X (x* − E_x)/v_eff, q = K_θ (π/2 − rc − E_θ)/v_eff.
        J[0, 0] += ks * kr
        J[0, 2] = -ks
        drc_dv = -kr / _K_X * r * kv
        J[0, 3] = ks * (-drc_dv) - q * kv / v_eff
    if ka != 0.0:  # accel = clip((1 + K_V) v* − K_V E_v)
        drel = (0.0, -_K_P, 0.0, 1.0)  # ∂(v sin θ + K_P (y − E_y))
        dvf = drel if 0.0 < vf_raw < speed else zero
        ki = -(1.0 if di > 0 else (-1.0 if di < 0 else 0.0)) * intent * (1 - intent) / 0.01
        dfol = (0.0, -yields * intent * na * (1 - na) / 0.05, yields * na * ki, 0.0)
        dvt0 = _comb(after - speed, dmer, 0.0, zero)
        dvt = _comb(1.0 - follow, dvt0, vf - vt0, dfol)
        dvt = _comb(1.0, dvt, follow, dvf)
        dclose = (-sgn * c1 * (1 - c1) / 0.02 * c2, -c1 * c2 * (1 - c2) / 0.02, 0.0, 0.0)
        dvs = drel if vs_raw > 0 else zero
        dexc = _comb(1.0, dvt, -1.0, dvs) if vt - vsafe > 0 else zero
        dvtar = _comb(1.0, dvt, -excess, dclose)
        dvtar = _comb(1.0, dvtar, -close, dexc)
        _jacobian_row(J, 1, ka, dvtar, gv, cth, sth)
        J[1, 3] = -_K_V
    return steer, accel


@njit(cache=True, error_model="numpy", inline="always")
def _jacobian_row(J, row, d, src, gv, cth, sth):
    """Row ``row`` of E's control Jacobian from the partials ``src`` over the directions
    (E_x − x, E_y − y, x, v·sin θ), times the outer factor d."""
    da, db, dg, df = d * src[0], d * src[1], d * src[2], d * src[3]
    J[row, 0] = da
    J[row, 1] = db
    J[row, 4] = dg - da
    J[row, 5] = -db
    J[row, 6] = df * gv * cth
    J[row, 7] = df * sth


@njit(cache=True, error_model="numpy")
def _simulate(ego0, controls, env0, plans, ego_out, env_out):
    """Fill ego_out, env_out (M, T, 4) from starts (M, 4), controls (M, K, 2), plans (M, 11)."""
    J = np.empty((2, 8))
    z = np.empty(8)
    cs = np.empty(4)
    for m in range(ego0.shape[0]):
        for i in range(4):
            ego_out[m, 0, i] = ego0[m, i]
            env_out[m, 0, i] = env0[m, i]
        for t in range(ego_out.shape[1] - 1):
            for i in range(4):
                z[i] = env_out[m, t, i]
                z[4 + i] = ego_out[m, t, i]
            _trig(z, cs)
            steer, accel = _env_control(plans[m], z, cs, False, J)
            us = controls[m, t // STEPS_PER_INTERVAL, 0]
            ua = controls[m, t // STEPS_PER_INTERVAL, 1]
            _euler(ego_out[m, t], cs[2], cs[3], us, ua, ego_out[m, t + 1])
            _euler(env_out[m, t], cs[0], cs[1], steer, accel, env_out[m, t + 1])


@njit(cache=True, error_model="numpy", inline="always")
def _trig(z, cs):
    """cs (4,) = cos, sin of the environment car's and the ego's heading in z (8,)."""
    cs[0], cs[1] = math.cos(z[2]), math.sin(z[2])
    cs[2], cs[3] = math.cos(z[6]), math.sin(z[6])


@njit(cache=True, error_model="numpy", inline="always")
def _euler(s, c, sn, steer, accel, out):
    """One explicit Euler step of ``dynamics.step`` from s (4,) with c, sn = cos θ, sin θ."""
    x, y, th, v = s[0], s[1], s[2], s[3]
    out[0] = x + DT * v * c
    out[1] = y + DT * v * sn
    out[2] = th + DT * v * steer
    out[3] = v + DT * (accel - v)


def simulate_segments(
    ego0: np.ndarray,
    controls: np.ndarray,
    env0: np.ndarray,
    family: np.ndarray,
    params: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Ego and reactive environment-car states of M segments (compiled).

    Equals ``dynamics.rollout(ego0, controls)`` and ``scenarios.env_segment`` on it (to ~1e-12).

    Args:
        ego0, env0: (M, 4) start states; controls: (M, K, 2) ego controls per interval;
        family: (M,) family indices; params: (M, 4) scenario parameters.

    Returns:
        (ego_states, env_states), each (M, K·STEPS_PER_INTERVAL + 1, 4); row 0 the start.
    """
    ego0 = np.ascontiguousarray(ego0, dtype=float).reshape(-1, 4)
    env0 = np.ascontiguousarray(env0, dtype=float).reshape(-1, 4)
    controls = np.ascontiguousarray(controls, dtype=float).reshape(len(ego0), -1, 2)
    plans = segment_plans(env0, ego0, np.asarray(family).reshape(-1), np.asarray(params))
    n_states = controls.shape[1] * STEPS_PER_INTERVAL + 1
    ego = np.empty((len(ego0), n_states, 4))
    env = np.empty((len(ego0), n_states, 4))
    _simulate(ego0, controls, env0, np.ascontiguousarray(plans), ego, env)
    return ego, env


@njit(cache=True, error_model="numpy")
def _env_only(env0, ego, plans, env_out):
    """Fill env_out (M, T, 4) reacting to given ego states (M, T, 4)."""
    J = np.empty((2, 8))
    z = np.empty(8)
    cs = np.empty(4)
    for m in range(env0.shape[0]):
        for i in range(4):
            env_out[m, 0, i] = env0[m, i]
        for t in range(ego.shape[1] - 1):
            for i in range(4):
                z[i] = env_out[m, t, i]
                z[4 + i] = ego[m, t, i]
            _trig(z, cs)
            steer, accel = _env_control(plans[m], z, cs, False, J)
            _euler(env_out[m, t], cs[0], cs[1], steer, accel, env_out[m, t + 1])


def env_segment(
    env0: np.ndarray, ego_states: np.ndarray, family: np.ndarray, params: np.ndarray
) -> np.ndarray:
    """Compiled drop-in for ``scenarios.env_segment`` (same arguments and result, to ~1e-12).

    Args:
        env0: (M, 4) environment-car states at the segment start.
        ego_states: (M, T, 4) ego states over the segment.
        family: (M,) family indices; params: (M, 4) parameters.

    Returns:
        (M, T, 4) environment-car states; row 0 is ``env0``.
    """
    env0 = np.ascontiguousarray(env0, dtype=float).reshape(-1, 4)
    ego = np.ascontiguousarray(ego_states, dtype=float).reshape(len(env0), -1, 4)
    plans = segment_plans(env0, ego[:, 0], np.asarray(family).reshape(-1), np.asarray(params))
    out = np.empty(ego.shape)
    _env_only(env0, ego, np.ascontiguousarray(plans), out)
    return out


_XI_MAX = 9.0
"""|x|/L below which :func:`_road_and_lane` takes the two-exponential form (beyond it
exp(16ξ)² could overflow where exp(−8ξ²) has underflowed)."""
_E8, _E32 = math.exp(-8.0), math.exp(-32.0)
_FIVE_CENTRES = (
    SIGMA == LANE_WIDTH / 4
    and _ROAD.tolist() == [-2 * _L, 2 * _L]
    and _LANES.tolist() == [-_L, 0.0, _L]
)


@njit(cache=True, error_model="numpy", inline="always")
def _road_and_lane(gx):
    """Road-boundary and lane-centre Gaussian sums at x and their x-derivatives.

    The five centres are kL (k = −2…2) and σ = L/4, so exp(−(x − kL)²/(2σ²)) =
    exp(−8ξ²)·exp(16ξ)^k·exp(−8k²) with ξ = x/L: two exponentials instead of five (equal to
    the direct sums to ~1e−14 relative; a test compares them), direct far off the road."""
    xi = gx / _L
    if _FIVE_CENTRES and abs(xi) < _XI_MAX:
        a = math.exp(-8.0 * xi * xi)
        b = math.exp(16.0 * xi)
        ib = 1.0 / b
        e2, em2 = a * (b * b) * _E32, a * (ib * ib) * _E32
        e1, em1 = a * b * _E8, a * ib * _E8
        k = -16.0 / _L
        road = e2 + em2
        droad = k * ((xi - 2.0) * e2 + (xi + 2.0) * em2)
        lane = em1 + a + e1
        dlane = k * ((xi + 1.0) * em1 + xi * a + (xi - 1.0) * e1)
        return road, droad, lane, dlane
    road, droad, lane, dlane = 0.0, 0.0, 0.0, 0.0
    for c in _ROAD:
        e = math.exp(-((gx - c) ** 2) / _SIG2)
        road += e
        droad += -2.0 * (gx - c) / _SIG2 * e
    for c in _LANES:
        e = math.exp(-((gx - c) ** 2) / _SIG2)
        lane += e
        dlane += -2.0 * (gx - c) / _SIG2 * e
    return road, droad, lane, dlane


@njit(cache=True, error_model="numpy", inline="always")  # inlined: ~25% faster rollouts
def _state_value(A, rho, z, cs, g, gsep):
    """Per-state term Σ_k A_k ψ_k(z) − ρ·feasibility(z) and its gradient g (8,) wrt z.

    ψ are the five per-state features of ``features.state_features``; feasibility is
    :func:`_feasibility` (skipped when ρ = 0); gsep is an (8,) scratch.
    """
    ex, ey, gx, gy, gv = z[0], z[1], z[4], z[5], z[7]
    g[:] = 0.0
    road, droad, lane, dlane = _road_and_lane(gx)
    dx, dy = gx - ex, gy - ey
    c, s = cs[0], cs[1]
    a = dx * c + dy * s
    b = -dx * s + dy * c
    pa, pb = a / PROXIMITY_ALONG**2, b / PROXIMITY_ACROSS**2
    prox = math.exp(-0.5 * (a * pa + b * pb))
    # ∂a/∂(dx, dy, E_θ) = (c, s, b), ∂b/∂(dx, dy, E_θ) = (−s, c, −a).
    kx = -prox * (pa * c - pb * s)
    ky = -prox * (pa * s + pb * c)
    kth = -prox * (pa * b - pb * a)
    val = A[0] * road + A[1] * (gv - 1.0) ** 2 + A[2] * lane + A[3] * prox + A[4] * cs[3]
    g[4] = A[0] * droad + A[2] * dlane + A[3] * kx
    g[0] = -A[3] * kx
    g[5] = A[3] * ky
    g[1] = -A[3] * ky
    g[2] = A[3] * kth
    g[7] = 2.0 * A[1] * (gv - 1.0)
    g[6] = A[4] * cs[2]
    if rho != 0.0:
        val -= rho * _feasibility(z, cs, g, rho, gsep)
    return val


@njit(cache=True, error_model="numpy", inline="always")  # inlined: ~25% faster rollouts
def _separation(z, cs, gsep):
    """Separating-axis clearance of the two footprints (max over the four edge normals of
    |d·n| − summed half extents; > 0 iff disjoint, as ``dynamics.in_collision``) and its
    gradient gsep (8,) wrt z."""
    dx, dy = z[0] - z[4], z[1] - z[5]
    # δ = θ_b − θ_a (b: environment car, a: ego).
    cd = cs[0] * cs[2] + cs[1] * cs[3]
    sd = cs[1] * cs[2] - cs[0] * cs[3]
    acd, asd = abs(cd), abs(sd)
    scd = 1.0 if cd > 0 else (-1.0 if cd < 0 else 0.0)
    ssd = 1.0 if sd > 0 else (-1.0 if sd < 0 else 0.0)
    best = -1e300
    for k in range(4):
        c, s = (cs[2], cs[3]) if k < 2 else (cs[0], cs[1])
        if k % 2 == 0:  # along the car: normal (c, s)
            nx, ny, dnx, dny = c, s, -s, c
            ext = _HL + _HL * acd + _HW * asd
            dext = -_HL * scd * sd + _HW * ssd * cd  # ∂ext/∂δ, δ = θ_b − θ_a
        else:  # across: normal (−s, c)
            nx, ny, dnx, dny = -s, c, -c, -s
            ext = _HW + _HL * asd + _HW * acd
            dext = _HL * ssd * cd - _HW * scd * sd
        proj = dx * nx + dy * ny
        val = abs(proj) - ext
        if val > best:
            best = val
            sp = 1.0 if proj > 0 else (-1.0 if proj < 0 else 0.0)
            gsep[:] = 0.0
            gsep[0], gsep[1] = sp * nx, sp * ny
            gsep[4], gsep[5] = -sp * nx, -sp * ny
            gsep[6 if k < 2 else 2] += sp * (dx * dnx + dy * dny)
            gsep[2] -= dext
            gsep[6] += dext
    return best


_SEP_FAR2 = 2.0 * (_HL + math.hypot(_HL, _HW) + SEPARATION_SOFT) ** 2 * (1.0 + 1e-9)
"""Squared centre distance beyond which the separating-axis clearance exceeds
``SEPARATION_SOFT``: the ego's two edge normals n₁, n₂ give max_k |d·n_k| ≥ |d|/√2, and on
either the summed half extents are at most L/2 + √((L/2)² + (W/2)²), so :func:`_feasibility`
skips the four-axis test there (the penalty is exactly 0 either way)."""


@njit(cache=True, error_model="numpy", inline="always")
def _hinge(over, scale):
    """Penalty of a violation ``over`` > 0 in units of ``scale`` and its derivative wrt
    ``over``: r² plus a Huber term (r²/(2δ) below δ = ``HUBER``, r − δ/2 above), so the slope
    grows at once past the soft limit yet the penalty stays continuously differentiable (a
    kink there stalls L-BFGS-B's line search)."""
    r = over / scale
    if r < HUBER:
        return r * r + r * r / (2 * HUBER), (2 * r + r / HUBER) / scale
    return r * r + r - HUBER / 2, (2 * r + 1.0) / scale


@njit(cache=True, error_model="numpy", inline="always")  # inlined: ~25% faster rollouts
def _feasibility(z, cs, g, rho, gsep):
    """Penalty of one state (road edges, heading, overlap; see ``ROAD_SOFT``,
    ``HEADING_SOFT``, ``SEPARATION_SOFT``, ``PENALTY_SCALES``); adds −ρ·its gradient wrt z
    into g (8,)."""
    gx, gth = z[4], z[6]
    c, s = cs[2], cs[3]
    pen = 0.0
    # Footprint's reach across the road: |x| + (L/2)|cos θ| + (W/2)|sin θ|.
    sc = 1.0 if c > 0 else (-1.0 if c < 0 else 0.0)
    ss = 1.0 if s > 0 else (-1.0 if s < 0 else 0.0)
    over = abs(gx) + _HL * abs(c) + _HW * abs(s) - ROAD_SOFT
    if over > 0:
        p, dp = _hinge(over, PENALTY_SCALES[0])
        pen += p
        g[4] -= rho * dp * (1.0 if gx > 0 else -1.0)
        g[6] -= rho * dp * (-_HL * sc * s + _HW * ss * c)
    dh = gth - _HALF_PI
    over = abs(dh) - HEADING_SOFT
    if over > 0:
        p, dp = _hinge(over, PENALTY_SCALES[1])
        pen += p
        g[6] -= rho * dp * (1.0 if dh > 0 else -1.0)
    dx, dy = z[0] - z[4], z[1] - z[5]
    if dx * dx + dy * dy >= _SEP_FAR2:  # clearance > SEPARATION_SOFT for sure: no penalty
        return pen
    over = SEPARATION_SOFT - _separation(z, cs, gsep)
    if over > 0:
        p, dp = _hinge(over, PENALTY_SCALES[2])
        pen += p
        for j in range(8):
            g[j] += rho * dp * gsep[j]
    return pen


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


def feasibility(ego: np.ndarray, env: np.ndarray) -> np.ndarray:
    """Mean over states of the feasibility penalty (road edges, heading, overlap): (...,).

    ego, env: (..., T, 4) states. The compiled per-state penalty, for the finite-difference
    planner and for reports.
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


def simulate_plan(
    ego0: np.ndarray, env0: np.ndarray, plan: np.ndarray, controls: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`simulate_segments` of B candidates from one start whose E plan (11,)
    (:func:`segment_plans`) is already known: (ego_states, env_states), each (B, T, 4)."""
    controls = np.ascontiguousarray(controls, dtype=float).reshape(-1, INTERVALS, 2)
    b = len(controls)
    ego = np.empty((b, STEPS + 1, 4))
    env = np.empty((b, STEPS + 1, 4))
    _simulate(np.ascontiguousarray(np.broadcast_to(ego0, (b, 4)), dtype=float), controls,
              np.ascontiguousarray(np.broadcast_to(env0, (b, 4)), dtype=float),
              np.ascontiguousarray(np.broadcast_to(plan, (b, len(PLAN_FIELDS))), dtype=float),
              ego, env)  # fmt: skip
    return ego, env


@njit(cache=True, error_model="numpy", fastmath=_FAST)
def _eval_min(x, ego0, env0, p, env_fixed, a, offset, rho, acc, g, Z, CS, GZ, JE, ST, V):
    """F = −J(x) and g = −∂J/∂x (the minimisation form) by the adjoint."""
    f = -_objective_adjoint(x, ego0, env0, p, env_fixed, a, offset, rho, acc, g, Z, CS, GZ, JE,
                            ST, V)  # fmt: skip
    for k in range(g.shape[0]):
        g[k] = -g[k]
    return f


_C1, _C2 = 1e-3, 0.9
"""Sufficient-decrease and curvature constants of the line search (L-BFGS-B's ftol, gtol)."""
_MAX_EVALS_PER_SEARCH = 20


@njit(cache=True, error_model="numpy")
def _cauchy_point(x, g, B, xc, d, z, Bz):
    """The generalised Cauchy point xc of the quadratic model g·(y − x) + ½ (y − x)ᵀB(y − x)
    along the projected steepest-descent path P(x − t g) in the box [−1, 1]^n: its first
    local minimiser, segment by segment between the breakpoints (Nocedal & Wright §16.7)."""
    n = x.shape[0]
    brk = np.empty(n)
    for k in range(n):
        if g[k] < 0.0:
            brk[k] = (x[k] - 1.0) / g[k]
        elif g[k] > 0.0:
            brk[k] = (x[k] + 1.0) / g[k]
        else:
            brk[k] = np.inf
        d[k] = -g[k] if brk[k] > 0.0 else 0.0
        z[k] = 0.0
    order = np.argsort(brk)
    t_old, j = 0.0, 0
    while j < n and brk[order[j]] <= 0.0:
        j += 1
    while True:
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += B[a, b] * z[b]
            Bz[a] = acc
        f1, f2 = 0.0, 0.0
        for a in range(n):
            if d[a] != 0.0:
                f1 += (g[a] + Bz[a]) * d[a]
                acc = 0.0
                for b in range(n):
                    acc += B[a, b] * d[b]
                f2 += d[a] * acc
        t_next = brk[order[j]] if j < n else np.inf
        if f1 >= 0.0:  # the model rises from here on: stop at t_old
            break
        dt = t_next - t_old
        if f2 > 0.0 and -f1 / f2 < dt:
            tau = -f1 / f2
            for a in range(n):
                z[a] += tau * d[a]
            break
        if j >= n:  # f2 ≤ 0 with no breakpoint left cannot happen in a box; stay safe
            break
        for a in range(n):
            z[a] += dt * d[a]
        t_old = t_next
        while j < n and brk[order[j]] <= t_next:
            k = order[j]
            z[k] = (1.0 if g[k] < 0.0 else -1.0) - x[k]  # exactly at its bound
            d[k] = 0.0
            j += 1
    for k in range(n):
        xc[k] = min(max(x[k] + z[k], -1.0), 1.0)


@njit(cache=True, error_model="numpy")
def _subspace_step(x, g, B, xc, xbar, r, L, idx):
    """xbar: the minimiser of the model over the variables free at the Cauchy point xc
    (the others held), B_FF Δ = −(g + B(xc − x))_F by Cholesky, then projected into the box
    and, when that is no descent direction, truncated to the box instead (Morales & Nocedal
    2011). False if B_FF is not positive definite."""
    n = x.shape[0]
    m = 0
    for k in range(n):
        xbar[k] = xc[k]
        if -1.0 < xc[k] < 1.0:
            idx[m] = k
            m += 1
    if m == 0:
        return True
    for a in range(m):
        ka = idx[a]
        acc = g[ka]
        for b in range(n):
            acc += B[ka, b] * (xc[b] - x[b])
        r[a] = -acc
    for a in range(m):  # Cholesky of B_FF into L (lower)
        for b in range(a + 1):
            acc = B[idx[a], idx[b]]
            for c in range(b):
                acc -= L[a, c] * L[b, c]
            if a == b:
                if acc <= 0.0:
                    return False
                L[a, a] = math.sqrt(acc)
            else:
                L[a, b] = acc / L[b, b]
    for a in range(m):  # forward, then backward substitution: r ← B_FF⁻¹ r
        acc = r[a]
        for c in range(a):
            acc -= L[a, c] * r[c]
        r[a] = acc / L[a, a]
    for a in range(m - 1, -1, -1):
        acc = r[a]
        for c in range(a + 1, m):
            acc -= L[c, a] * r[c]
        r[a] = acc / L[a, a]
    slope = 0.0
    for a in range(m):
        k = idx[a]
        xbar[k] = min(max(xc[k] + r[a], -1.0), 1.0)
    for k in range(n):
        slope += g[k] * (xbar[k] - x[k])
    if slope < 0.0:
        return True
    alpha = 1.0
    for a in range(m):
        k = idx[a]
        if r[a] > 0.0:
            alpha = min(alpha, (1.0 - xc[k]) / r[a])
        elif r[a] < 0.0:
            alpha = min(alpha, (-1.0 - xc[k]) / r[a])
    for a in range(m):
        k = idx[a]
        xbar[k] = min(max(xc[k] + alpha * r[a], -1.0), 1.0)
    return True


_LS_SLOTS = 15
_XTOL = 0.1
"""The line search is Moré and Thuente's (1994), as MINPACK-2's dcsrch, which L-BFGS-B calls
with ftol = ``_C1``, gtol = ``_C2``, xtol = 0.1 and stpmin = 0. Its state is the vector
``ls`` (_LS_SLOTS,): brackt, stage, finit, ginit, gtest, width, width1, stx, fx, gx, sty,
fy, gy, stmin, stmax."""


@njit(cache=True, error_model="numpy")
def _search_start(ls, stp, f, g, stpmax):
    """Start a search with trial step ``stp`` from value f and slope g < 0: (stp, 0)."""
    ls[0], ls[1], ls[2], ls[3], ls[4] = 0.0, 1.0, f, g, _C1 * g
    ls[5], ls[6] = stpmax, stpmax / 0.5
    ls[7], ls[8], ls[9] = 0.0, f, g
    ls[10], ls[11], ls[12] = 0.0, f, g
    ls[13], ls[14] = 0.0, stp + 4.0 * stp
    return stp, 0


@njit(cache=True, error_model="numpy")
def _search_step(ls, stp, f, g, stpmax):
    """Take the value f and slope g at trial ``stp``: (next trial, 0) or (stp, 1) when the
    strong Wolfe conditions hold, (stp, 2) on a stop that L-BFGS-B also accepts as the step
    (the interval below xtol, rounding, or the cap reached with decrease)."""
    brackt, stage = ls[0] > 0.5, ls[1]
    finit, ginit, gtest = ls[2], ls[3], ls[4]
    stx, fx, gx, sty, fy, gy, stmin, stmax = (
        ls[7],
        ls[8],
        ls[9],
        ls[10],
        ls[11],
        ls[12],
        ls[13],
        ls[14],
    )
    ftest = finit + stp * gtest
    if stage == 1.0 and f <= ftest and g >= 0.0:
        stage = 2.0
    if f <= ftest and abs(g) <= _C2 * -ginit:
        return stp, 1
    if brackt and (stp <= stmin or stp >= stmax):
        return stp, 2
    if brackt and stmax - stmin <= _XTOL * stmax:
        return stp, 2
    if stp == stpmax and f <= ftest and g <= gtest:
        return stp, 2
    if stage == 1.0 and f <= fx and f > ftest:  # the modified function ψ = f − stp·gtest
        stx, fxm, gxm, sty, fym, gym, stp, brackt = _dcstep(
            stx, fx - stx * gtest, gx - gtest, sty, fy - sty * gtest, gy - gtest, stp,
            f - stp * gtest, g - gtest, brackt, stmin, stmax)  # fmt: skip
        fx, fy, gx, gy = fxm + stx * gtest, fym + sty * gtest, gxm + gtest, gym + gtest
    else:
        stx, fx, gx, sty, fy, gy, stp, brackt = _dcstep(stx, fx, gx, sty, fy, gy, stp, f, g,
                                                        brackt, stmin, stmax)  # fmt: skip
    width, width1 = ls[5], ls[6]
    if brackt:
        if abs(sty - stx) >= 0.66 * width1:
            stp = stx + 0.5 * (sty - stx)
        width1 = width
        width = abs(sty - stx)
        stmin, stmax = min(stx, sty), max(stx, sty)
    else:
        stmin = stp + 1.1 * (stp - stx)
        stmax = stp + 4.0 * (stp - stx)
    stp = min(max(stp, 0.0), stpmax)
    if brackt and (stp <= stmin or stp >= stmax or stmax - stmin <= _XTOL * stmax):
        stp = stx
    ls[0], ls[1], ls[5], ls[6] = 1.0 if brackt else 0.0, stage, width, width1
    ls[7], ls[8], ls[9], ls[10], ls[11], ls[12], ls[13], ls[14] = (
        stx,
        fx,
        gx,
        sty,
        fy,
        gy,
        stmin,
        stmax,
    )
    return stp, 0


@njit(cache=True, error_model="numpy", inline="always")
def _cubic(f1, f2, t1, t2, d1, d2, negate):
    """θ and γ of the cubic through (t1, f1, slope d1) and (t2, f2, slope d2) that
    :func:`_dcstep` interpolates with (γ's sign flipped when ``negate``), scaled against
    overflow as MINPACK-2 does."""
    theta = 3.0 * (f1 - f2) / (t2 - t1) + d1 + d2
    sm = max(abs(theta), abs(d1), abs(d2))
    gamma = sm * math.sqrt(max(0.0, (theta / sm) ** 2 - (d1 / sm) * (d2 / sm)))
    return theta, -gamma if negate else gamma


@njit(cache=True, error_model="numpy")
def _dcstep(stx, fx, dx, sty, fy, dy, stp, fp, dp, brackt, stpmin, stpmax):
    """One safeguarded step of the Moré–Thuente search: the new interval of uncertainty
    (stx, sty) with the values and slopes at its ends, and the next trial step, by cubic and
    quadratic interpolation of the best point stx and the trial stp (their four cases)."""
    sgnd = dp * (dx / abs(dx)) if dx != 0.0 else 0.0
    if fp > fx:  # higher value: the minimum is bracketed
        theta, gamma = _cubic(fx, fp, stx, stp, dx, dp, stp < stx)
        pp = (gamma - dx) + theta
        qq = ((gamma - dx) + gamma) + dp
        stpc = stx + pp / qq * (stp - stx)
        stpq = stx + ((dx / ((fx - fp) / (stp - stx) + dx)) / 2.0) * (stp - stx)
        stpf = stpc if abs(stpc - stx) <= abs(stpq - stx) else stpc + (stpq - stpc) / 2.0
        brackt = True
    elif sgnd < 0.0:  # slopes of opposite sign: bracketed
        theta, gamma = _cubic(fx, fp, stx, stp, dx, dp, stp > stx)
        pp = (gamma - dp) + theta
        qq = ((gamma - dp) + gamma) + dx
        stpc = stp + pp / qq * (stx - stp)
        stpq = stp + (dp / (dp - dx)) * (stx - stp)
        stpf = stpc if abs(stpc - stp) > abs(stpq - stp) else stpq
        brackt = True
    elif abs(dp) < abs(dx):  # same sign, the slope decreases in magnitude
        theta, gamma = _cubic(fx, fp, stx, stp, dx, dp, stp > stx)
        pp = (gamma - dp) + theta
        qq = (gamma + (dx - dp)) + gamma
        r = pp / qq
        if r < 0.0 and gamma != 0.0:
            stpc = stp + r * (stx - stp)
        elif stp > stx:
            stpc = stpmax
        else:
            stpc = stpmin
        stpq = stp + (dp / (dp - dx)) * (stx - stp)
        if brackt:
            stpf = stpc if abs(stpc - stp) < abs(stpq - stp) else stpq
            if stp > stx:
                stpf = min(stp + 0.66 * (sty - stp), stpf)
            else:
                stpf = max(stp + 0.66 * (sty - stp), stpf)
        else:
            stpf = stpc if abs(stpc - stp) > abs(stpq - stp) else stpq
            stpf = min(max(stpf, stpmin), stpmax)
    else:  # same sign, the slope does not decrease
        if brackt:
            theta, gamma = _cubic(fp, fy, stp, sty, dy, dp, stp > sty)
            pp = (gamma - dp) + theta
            qq = ((gamma - dp) + gamma) + dy
            stpf = stp + pp / qq * (sty - stp)
        elif stp > stx:
            stpf = stpmax
        else:
            stpf = stpmin
    if fp > fx:
        sty, fy, dy = stp, fp, dp
    else:
        if sgnd < 0.0:
            sty, fy, dy = stx, fx, dx
        stx, fx, dx = stp, fp, dp
    return stx, fx, dx, sty, fy, dy, stpf, brackt


@njit(cache=True, error_model="numpy")
def _lbfgs_matrix(B, S, Y, stored, head, memory, Bs):
    """B (n, n) = the limited-memory BFGS matrix of the last ``stored`` pairs (s, y) of the
    ring S, Y (next slot ``head``): θI with θ = yᵀy/sᵀy of the newest pair, then the BFGS
    update by each pair from the oldest on (the matrix L-BFGS-B's compact form represents);
    the identity when no pair is stored."""
    n = B.shape[0]
    theta = 1.0
    if stored > 0:
        i = (head - 1) % memory
        sy, yy = 0.0, 0.0
        for k in range(n):
            sy += S[i, k] * Y[i, k]
            yy += Y[i, k] * Y[i, k]
        theta = yy / sy
    for a in range(n):
        for b in range(n):
            B[a, b] = theta if a == b else 0.0
    for j in range(stored):
        i = (head - stored + j) % memory
        sy, sBs = 0.0, 0.0
        for a in range(n):
            acc = 0.0
            for b in range(n):
                acc += B[a, b] * S[i, b]
            Bs[a] = acc
            sBs += S[i, a] * acc
            sy += S[i, a] * Y[i, a]
        if sBs <= 0.0 or sy <= 0.0:
            continue
        for a in range(n):
            for b in range(n):
                B[a, b] += Y[i, a] * Y[i, b] / sy - Bs[a] * Bs[b] / sBs


@njit(cache=True, error_model="numpy")
def _bfgsb(X0, maxiter, memory, ftol, pgtol, ego0, env0, p, env_fixed, A, offsets, rho, acc, Xout,
           Fout, stats, Z, CS, GZ, JE, ST, V):  # fmt: skip
    """Minimise F_r(x) = −J(x) (run r's weights) over the box [−1, 1]^K from every start X0[r],
    all compiled: the L-BFGS-B iteration of Byrd, Lu, Nocedal and Zhu (1995) as scipy runs it
    (generalised Cauchy point, subspace minimisation over the free variables, projected or
    else truncated to the box, Moré–Thuente's search for the strong Wolfe conditions up to
    the largest step in the box, 20 evaluations at most), with the limited-memory matrix of
    the last ``memory`` pairs formed densely (:func:`_lbfgs_matrix`; K = 10 variables, so a
    K × K matrix is cheaper than the compact form). Its iterates equal scipy's to rounding
    (tests/driving/test_rollout.py). A run that stops on its decrease test (relative
    decrease ≤ ftol) before ``maxiter`` iterations starts again from where it is with empty
    memory, and stops when the restart's first step does not decrease more (the warm
    restarts of ``planner._lbfgsb_lockstep``); it stops on a projected gradient ≤ pgtol, or
    on a failed search with empty memory. Writes Xout (R, K), Fout (R,), stats (R, 2) =
    (iterations, evaluations)."""
    R, n = X0.shape
    B = np.empty((n, n))
    L = np.zeros((n, n))
    S, Y = np.zeros((memory, n)), np.zeros((memory, n))
    x, g, xc, xbar, d = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    xt, gt = np.empty(n), np.empty(n)
    z, Bz, r_, Bs = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    idx = np.empty(n, dtype=np.int64)
    ls = np.zeros(_LS_SLOTS)
    for r in range(R):
        a, off = A[r], offsets[r]
        for k in range(n):
            x[k] = min(max(X0[r, k], -1.0), 1.0)
        f = _eval_min(x, ego0, env0, p, env_fixed, a, off, rho, acc, g, Z, CS, GZ, JE, ST, V)
        nfev, it, fresh, stalled, stored, head = 1, 0, True, False, 0, 0
        while it < maxiter:
            if fresh:
                stored = 0
            _lbfgs_matrix(B, S, Y, stored, head, memory, Bs)
            pg = 0.0
            for k in range(n):
                pg = max(pg, abs(min(max(x[k] - g[k], -1.0), 1.0) - x[k]))
            if pg <= pgtol:
                break
            _cauchy_point(x, g, B, xc, d, z, Bz)
            if not _subspace_step(x, g, B, xc, xbar, r_, L, idx):
                for k in range(n):
                    xbar[k] = xc[k]
            slope, dn = 0.0, 0.0
            for k in range(n):
                d[k] = xbar[k] - x[k]
                slope += g[k] * d[k]
                dn += d[k] * d[k]
            if not slope < 0.0:
                if fresh:
                    break
                fresh = True
                continue
            # Line search on φ(t) = F(x + t d), t ∈ (0, 1] (x + t d stays in the box).
            # Steps beyond 1 stay in the box up to stpmax (L-BFGS-B's cap; 1 on a first
            # iteration, as all variables are boxed).
            stpmax = 1.0
            if not fresh:
                stpmax = 1e10
                for k in range(n):
                    if d[k] > 0.0:
                        stpmax = min(stpmax, (1.0 - x[k]) / d[k])
                    elif d[k] < 0.0:
                        stpmax = min(stpmax, (-1.0 - x[k]) / d[k])
                stpmax = max(stpmax, 1.0)
            ls[:] = 0.0
            step, state = _search_start(ls, 1.0, f, slope, stpmax)
            ft, st = f, slope
            for _ in range(_MAX_EVALS_PER_SEARCH):
                for k in range(n):
                    xt[k] = min(max(x[k] + step * d[k], -1.0), 1.0)
                ft = _eval_min(xt, ego0, env0, p, env_fixed, a, off, rho, acc, gt, Z, CS, GZ, JE,
                               ST, V)  # fmt: skip
                nfev += 1
                st = 0.0
                for k in range(n):
                    st += gt[k] * d[k]
                step, state = _search_step(ls, step, ft, st, stpmax)
                if state != 0:
                    break
            if state == 0 or ft > f:  # no acceptable step within the evaluations
                if fresh:
                    break
                fresh = True
                continue
            it += 1
            sy, yy = 0.0, 0.0
            for k in range(n):
                z[k] = xt[k] - x[k]
                Bz[k] = gt[k] - g[k]
                sy += z[k] * Bz[k]
                yy += Bz[k] * Bz[k]
            small = (f - ft) <= ftol * max(abs(f), abs(ft), 1.0)
            for k in range(n):
                x[k], g[k] = xt[k], gt[k]
            f = ft
            if sy > 2.2e-16 * yy:  # keep the pair (s, y) = (z, Bz)
                for k in range(n):
                    S[head, k], Y[head, k] = z[k], Bz[k]
                head = (head + 1) % memory
                stored = min(stored + 1, memory)
                fresh = False
            if small:
                if stalled:
                    break
                fresh, stalled = True, True
            else:
                stalled = False
        for k in range(n):
            Xout[r, k] = x[k]
        Fout[r] = f
        stats[r, 0], stats[r, 1] = it, nfev


_FAR = _quality._FAR  # the centre distance beyond which quality.gaps does not look closer
_CORNER_ALONG = np.array([1.0, 1.0, -1.0, -1.0]) * _HL
_CORNER_ACROSS = np.array([1.0, -1.0, -1.0, 1.0]) * _HW


@njit(cache=True, error_model="numpy")
def _corners(z, out):
    c, s = math.cos(z[2]), math.sin(z[2])
    for k in range(4):
        out[k, 0] = z[0] + _CORNER_ALONG[k] * c - _CORNER_ACROSS[k] * s
        out[k, 1] = z[1] + _CORNER_ALONG[k] * s + _CORNER_ACROSS[k] * c


@njit(cache=True, error_model="numpy")
def _corner_to_edges(p, q):
    best = np.inf
    for j in range(4):
        for k in range(4):
            k1 = (k + 1) % 4
            dx, dy = q[k1, 0] - q[k, 0], q[k1, 1] - q[k, 1]
            rx, ry = p[j, 0] - q[k, 0], p[j, 1] - q[k, 1]
            t = min(max((rx * dx + ry * dy) / (dx * dx + dy * dy), 0.0), 1.0)
            ex, ey = rx - t * dx, ry - t * dy
            best = min(best, math.sqrt(ex * ex + ey * ey))
    return best


@njit(cache=True, error_model="numpy")
def _contact_rows(ego, env, hits, gap):
    """Per state t: the footprints overlap (separating-axis test, touching counts) and the
    footprint gap (0 when they overlap; ≥ 0.1 beyond ``_FAR``), as ``dynamics.in_collision``
    and ``quality.gaps`` compute them."""
    ax = np.empty((4, 2))
    ca, cb = np.empty((4, 2)), np.empty((4, 2))
    for t in range(ego.shape[0]):
        a, b = ego[t], env[t]
        dx, dy = b[0] - a[0], b[1] - a[1]
        c0, s0, c1, s1 = math.cos(a[2]), math.sin(a[2]), math.cos(b[2]), math.sin(b[2])
        ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1] = c0, s0, -s0, c0
        ax[2, 0], ax[2, 1], ax[3, 0], ax[3, 1] = c1, s1, -s1, c1
        separated = False
        for i in range(4):
            u, v = ax[i, 0], ax[i, 1]
            extent = 0.0
            for f in range(2):
                extent += _HL * abs(ax[2 * f, 0] * u + ax[2 * f, 1] * v)
                extent += _HW * abs(ax[2 * f + 1, 0] * u + ax[2 * f + 1, 1] * v)
            if abs(dx * u + dy * v) > extent:
                separated = True
        hits[t] = not separated
        centre = math.hypot(dx, dy)
        if centre >= _FAR:
            gap[t] = max(centre - _FAR + 0.1, 0.1)
        elif not separated:
            gap[t] = 0.0
        else:
            _corners(a, ca)
            _corners(b, cb)
            gap[t] = min(_corner_to_edges(ca, cb), _corner_to_edges(cb, ca))


def contacts(ego: np.ndarray, env: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(overlap (T,) bool, footprint gap (T,)) of two cars' states (T, 4): compiled, equal to
    ``dynamics.in_collision`` and ``quality.gaps`` (to rounding) at ~1/50 of their cost, for
    the clips' collision flags and minimum gap."""
    ego, env = _owned(ego), _owned(env)
    if ego.ndim != 2 or ego.shape != env.shape or ego.shape[1] != 4:
        raise ValueError("ego and environment states must both have shape (T, 4)")
    hits, gap = np.empty(len(ego), dtype=np.bool_), np.empty(len(ego))
    _contact_rows(ego, env, hits, gap)
    return hits, gap
