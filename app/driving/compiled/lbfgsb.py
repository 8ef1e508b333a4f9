"""The compiled L-BFGS-B (numba): every run of a planner item minimised in one call.

:func:`_bfgsb` is the iteration of Byrd, Lu, Nocedal and Zhu (1995) as scipy runs it: the
generalised Cauchy point (:func:`_cauchy_point`), the subspace step over the free variables
(:func:`_subspace_step`), Moré and Thuente's line search (:func:`_search_start`,
:func:`_search_step`, :func:`_dcstep`) and the dense limited-memory matrix
(:func:`_lbfgs_matrix`), on the objective's minimisation form (``objective._eval_min``). See
docs/driving.md, "Planner"; tests/driving/test_compiled.py checks its iterates against scipy's.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.driving.compiled.objective import _eval_min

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
    (tests/driving/test_compiled.py). A run that stops on its decrease test (relative
    decrease ≤ ftol) before ``maxiter`` iterations starts again from where it is with empty
    memory, and stops when the restart's first step does not decrease more (the warm
    restarts of ``reference._lbfgsb_lockstep``); it stops on a projected gradient ≤ pgtol, or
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
