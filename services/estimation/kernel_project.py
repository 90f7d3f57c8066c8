"""Compiled twin of :mod:`services.estimation.projection` (paper eqs. 16–23) with the EKF's constraints.

The constraints of :meth:`LegEKF._cons_values`: unit quaternion (eq. 16), zero thigh yaw (eq. 17), in
stance toe x, y = 0 (eq. 18), toe and heel z ≥ 0 (eqs. 19–20).  The projection is
:meth:`Projector.project`: skipped when already feasible to ``tol``; phase 1 the closed-form KKT solution
of the linearised QP (eq. 21), with the exact active-set enumeration of the two inequalities; phase 2
Newton steps onto the nonlinear constraints.  The small SPD solves are the reference's
:func:`~services.estimation.projection.chol_solve` (closed form for 1×1 and 2×2, Cholesky above), so the
active-set decisions are the reference's.

When no active-set candidate satisfies the KKT conditions the reference calls piqp; the kernel does not:
it reports it (:data:`NEED_PIQP`) and the step is redone by the reference from the same state
(:class:`~services.estimation.compiled.CompiledLegEKF`).
"""
from __future__ import annotations

import math

import numpy as np

from services.common.jit import njit
from services.estimation.kernel_layout import (M_TX, MAX_VIOL, N, P_MAX_ITER, P_TOL, PS_ACTIVE, PS_CALLS, PS_ITER,
                                               PS_SKIP, PS_UNCONV)
from services.estimation.kernel_predict import drot_rows, rot9
from services.estimation.kernel_update import drot_z

OK, SINGULAR, NEED_PIQP = 0, 1, 2


@njit
def cons(x, c_toe, c_heel, toe_xy, md, g, J):
    """g (equalities, then the inequalities ≥ 0) and J = ∂g/∂x (rows) at x; returns (n, n_eq)."""
    w, a, b, c = x[0], x[1], x[2], x[3]
    R = np.empty(9)
    rot9(w, a, b, c, R)
    t0, t1, t2 = md[M_TX], md[M_TX + 1], md[M_TX + 2]
    r0 = R[0] * t0 + R[1] * t1 + R[2] * t2
    r1 = R[3] * t0 + R[4] * t1 + R[5] * t2
    pz = x[6]
    g[0] = w * w + a * a + b * b + c * c - 1.0                 # eq. 16
    g[1] = math.atan2(r1, r0)                                  # eq. 17
    toe_z = R[6] * c_toe[0] + R[7] * c_toe[1] + R[8] * c_toe[2]
    heel_z = R[6] * c_heel[0] + R[7] * c_heel[1] + R[8] * c_heel[2]
    for i in range(6):
        for j in range(N):
            J[i, j] = 0.0
    J[0, 0], J[0, 1], J[0, 2], J[0, 3] = 2 * w, 2 * a, 2 * b, 2 * c
    D = np.empty((3, 4))
    drot_rows(w, a, b, c, t0, t1, t2, D)
    den = r0 * r0 + r1 * r1
    for k in range(4):
        J[1, k] = (r0 * D[1, k] - r1 * D[0, k]) / den
    if toe_xy:                                                 # eq. 18
        g[2] = R[0] * c_toe[0] + R[1] * c_toe[1] + R[2] * c_toe[2] + x[4]
        g[3] = R[3] * c_toe[0] + R[4] * c_toe[1] + R[5] * c_toe[2] + x[5]
        n_eq = 4
        drot_rows(w, a, b, c, c_toe[0], c_toe[1], c_toe[2], D)
        for i in range(3):
            for k in range(4):
                J[2 + i, k] = D[i, k]
            J[2 + i, 4 + i] = 1.0
    else:
        n_eq = 2
        drot_z(w, a, b, c, c_toe[0], c_toe[1], c_toe[2], J[n_eq], 0)
        J[n_eq, 6] = 1.0
    g[n_eq] = toe_z + pz                                       # eq. 19
    g[n_eq + 1] = heel_z + pz                                  # eq. 20
    drot_z(w, a, b, c, c_heel[0], c_heel[1], c_heel[2], J[n_eq + 1], 0)
    J[n_eq + 1, 6] = 1.0
    return n_eq + 2, n_eq


@njit
def violation(g, n, n_eq, active):
    """max |equality|, |active inequality|, inequality shortfall (``projection._violation``)."""
    v = 0.0
    for i in range(n):
        e = g[i]
        if i < n_eq or active[i - n_eq]:
            e = abs(e)
        else:
            e = -e
        if e > v:
            v = e
    return v


@njit
def chol_solve(A, n, b, x):
    """x = A[:n, :n]⁻¹ b for a small SPD A (``projection.chol_solve``); False when not positive definite."""
    if n == 1:
        d = A[0, 0]
        if not d > 0.0:
            return False
        x[0] = b[0] / d
        return True
    if n == 2:
        a, c = A[0, 0], A[1, 1]
        bb = A[1, 0]
        det = a * c - bb * bb
        if not (a > 0.0 and det > 0.0):
            return False
        x[0] = (c * b[0] - bb * b[1]) / det
        x[1] = (a * b[1] - bb * b[0]) / det
        return True
    L = np.zeros((n, n))
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / d
    for i in range(n):
        v = b[i]
        for k in range(i):
            v -= L[i, k] * x[k]
        x[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = x[i]
        for k in range(i + 1, n):
            v -= L[k, i] * x[k]
        x[i] = v / L[i, i]
    return True


@njit
def _solve_rows(JSJ, g, rows, nr, lam):
    A = np.empty((nr, nr))
    b = np.empty(nr)
    for i in range(nr):
        b[i] = g[rows[i]]
        for j in range(nr):
            A[i, j] = JSJ[rows[i], rows[j]]
    return chol_solve(A, nr, b, lam)


@njit
def _move(x_hat, SJt, rows, nr, lam, x):
    """x = x̂ − Σ Jᵀ[:, rows] λ."""
    for i in range(N):
        v = 0.0
        for k in range(nr):
            v += SJt[i, rows[k]] * lam[k]
        x[i] = x_hat[i] - v


@njit
def active_set(x_hat, SJt, JSJ, g, n, n_eq, lin, tol, si, x, active):
    """``Projector._active_set``: candidates in the reference's order (violated singles, both, the others);
    the first that satisfies the KKT conditions gives x and the active flags.  False when none does."""
    n_in = n - n_eq
    cand = np.zeros((4, 2), np.bool_)
    nc = 0
    for i in range(n_in):
        if lin[i] < -tol:
            cand[nc, i] = True
            nc += 1
    if n_in > 1:
        for i in range(n_in):
            cand[nc, i] = True
        nc += 1
    for i in range(n_in):
        if not lin[i] < -tol:
            cand[nc, i] = True
            nc += 1
    rows = np.empty(6, np.int64)
    lam = np.empty(6)
    for ci in range(nc):
        nr = 0
        for i in range(n_eq):
            rows[nr] = i
            nr += 1
        for i in range(n_in):
            if cand[ci, i]:
                rows[nr] = n_eq + i
                nr += 1
        if not _solve_rows(JSJ, g, rows, nr, lam):
            continue                    # dependent rows (e.g. toe and heel at once on a flat foot)
        bad = False
        for k in range(n_eq, nr):
            if lam[k] > 1e-12:
                bad = True
        if bad:
            continue
        ok = True
        for i in range(n_in):
            if cand[ci, i]:
                continue
            li = g[n_eq + i]
            for k in range(nr):
                li -= JSJ[n_eq + i, rows[k]] * lam[k]
            if li < -tol:
                ok = False
                break
        if ok:
            si[PS_ACTIVE] += 1
            _move(x_hat, SJt, rows, nr, lam, x)
            for i in range(n_in):
                active[i] = cand[ci, i]
            return True
    return False


@njit
def _products(Sigma, J, n, SJt, JSJ):
    for i in range(N):
        for r in range(n):
            v = 0.0
            for k in range(N):
                v += Sigma[i, k] * J[r, k]
            SJt[i, r] = v
    for r in range(n):
        for c in range(n):
            v = 0.0
            for k in range(N):
                v += J[r, k] * SJt[k, c]
            JSJ[r, c] = v


@njit
def project(x_hat, Sigma, c_toe, c_heel, toe_xy, md, pa, si, sf, x_out):
    """Eqs. 16–23: x_out = the feasible point nearest to x̂ in the Σ⁻¹ metric.  Returns OK, SINGULAR (a KKT
    system not positive definite: the reference raises and the step declares divergence) or NEED_PIQP."""
    tol = pa[P_TOL]
    max_iter = int(pa[P_MAX_ITER])
    si[PS_CALLS] += 1
    g = np.empty(6)
    J = np.empty((6, N))
    n, n_eq = cons(x_hat, c_toe, c_heel, toe_xy, md, g, J)
    n_in = n - n_eq
    active = np.zeros(2, np.bool_)
    viol = violation(g, n, n_eq, active)
    if viol <= tol:
        si[PS_SKIP] += 1
        sf[MAX_VIOL] = viol
        for i in range(N):
            x_out[i] = x_hat[i]
        return OK
    # ---- phase 1: the linearised QP (eqs. 21–23)
    SJt = np.empty((N, 6))
    JSJ = np.empty((6, 6))
    _products(Sigma, J, n, SJt, JSJ)
    rows = np.empty(6, np.int64)
    for i in range(6):
        rows[i] = i
    lam = np.empty(6)
    if not _solve_rows(JSJ, g, rows, n_eq, lam):
        return SINGULAR
    x = np.empty(N)
    _move(x_hat, SJt, rows, n_eq, lam, x)
    lin = np.empty(2)
    any_viol = False
    for i in range(n_in):
        v = g[n_eq + i]
        for k in range(n_eq):
            v -= JSJ[n_eq + i, k] * lam[k]
        lin[i] = v
        if v < -tol:
            any_viol = True
    if any_viol:
        if not active_set(x_hat, SJt, JSJ, g, n, n_eq, lin, tol, si, x, active):
            return NEED_PIQP
    # ---- phase 2: Newton steps onto the nonlinear constraints
    best_v = math.inf
    best_x = x.copy()
    it = 0
    A = np.empty((6, N))
    r = np.empty(6)
    while True:
        n2 = 0.0
        for i in range(4):
            n2 += x[i] * x[i]
        s = 1.0 / math.sqrt(n2) if 0.0 < n2 < math.inf else math.nan
        for i in range(4):
            x[i] = x[i] * s
        n, n_eq = cons(x, c_toe, c_heel, toe_xy, md, g, J)
        for i in range(n_in):
            if not active[i] and g[n_eq + i] < -tol:
                active[i] = True
        viol = violation(g, n, n_eq, active)
        if viol < best_v:
            best_v = viol
            best_x[:] = x
        if viol <= tol or it >= max_iter:
            break
        it += 1
        nr = 0
        for i in range(n):
            if i < n_eq or active[i - n_eq]:
                for k in range(N):
                    A[nr, k] = J[i, k]
                r[nr] = g[i]
                nr += 1
        _products(Sigma, A, nr, SJt, JSJ)
        for i in range(nr):
            rows[i] = i
        if not _solve_rows(JSJ, r, rows, nr, lam):
            return SINGULAR
        x0 = x.copy()
        _move(x0, SJt, rows, nr, lam, x)
    si[PS_ITER] += it
    sf[MAX_VIOL] = best_v
    if best_v > 1e-6:
        si[PS_UNCONV] += 1
    for i in range(N):
        x_out[i] = best_x[i]
    return OK
