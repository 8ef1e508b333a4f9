"""The driving world compiled (numba): both cars' dynamics, the environment car's law, the
per-state features and feasibility terms, with their partial derivatives.

- :func:`simulate_segments` — ego ``dynamics.rollout`` plus ``scenarios.env_segment`` for a
  batch of segments, equal to the numpy pair to ~1e-12 (a test calls the live functions);
  :func:`simulate_plan` the same from one start with E's plan known; :func:`env_segment` a
  drop-in for ``scenarios.env_segment``;
- the per-step kernels the objective (``compiled.objective``) is built of: E's control law
  and its Jacobian (``_env_control``), the Euler step (``_euler``), the per-state features
  and feasibility penalty with their gradients (``_state_value``, ``_feasibility``);
- the planner's parameter map (``RATING_ACCEL``, :func:`accel_map`, :func:`physical_controls`,
  :func:`parameters_of`) and E's per-segment constants (:func:`segment_plans`).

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
