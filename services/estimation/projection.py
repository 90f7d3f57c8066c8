"""Constraint projection of the EKF mean (paper eqs. 16–23, after Gupta and Hauser).

The QP of eq. 21,

    x_proj = argmin (x − x̂)ᵀ Σ⁻¹ (x − x̂)   s.t.  A_eq x = b_eq (22),  A_ineq x ≤ b_ineq (23, erratum),

with the constraints linearised at x̂, is the paper's single solve (phase 1).
Design choice, for the 150 µs step budget:

* a state that already satisfies every constraint to ``tol`` is returned as it
  is: no QP (counted in ``stats.skipped``);
* with only equalities (and inequalities that stay satisfied) the QP has the
  closed-form KKT solution ``x = x̂ − Σ Aᵀ (A Σ Aᵀ)⁻¹ (A x̂ − b)``, which needs
  no Σ⁻¹ at all (one 2×2 to 4×4 Cholesky, in Python floats: :func:`chol_solve`);
  Σ Jᵀ and J Σ Jᵀ are formed once over all rows, so every active set below is
  a sub-block of them;
* when an inequality (toe / heel above the ground, eqs. 19–20) would be
  violated, the QP is still solved exactly: with two inequalities the
  active-set candidates can be enumerated (≤ 3 more closed-form KKT solves,
  each checked for the multiplier signs of eq. 23 and the other inequality).
  A piqp call made those steps several times as expensive as the others, and
  they are frequent enough (flat foot in stance) to set the p99.
  piqp (``solver="piqp"``, or whenever no candidate satisfies the KKT
  conditions, e.g. dependent toe and heel rows) solves the whitened problem
  ``x = x̂ + L y`` (Σ = L Lᵀ), whose Hessian is the identity: better
  conditioned than Σ⁻¹ and no inverse.  Both fix the active set; the tests
  check that they agree.

Phase 2 goes beyond the paper's "one solve was close enough": Newton steps,
each the Σ⁻¹-smallest correction from the current point onto the linearised
equalities and active inequalities, until the *nonlinear* constraints hold to
``tol`` (5e-10).  So the published estimate is feasible to 1e-9 — unit
quaternion, zero yaw, toe x, y = 0, toe and heel z ≥ 0 — not only to first
order.  The residual after phase 1 is second order in the correction (≈1e-8
at 1 kHz), so phase 2 usually only checks it (its Jacobians are then never
evaluated: ``cons`` may return them lazily); few steps need a Newton step.
With a unit-quaternion block every iterate is renormalised: the radial move is
the exact Σ⁻¹-nearest fix of eq. 16 when Σ q ≈ 0, as the EKF keeps it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.linalg.lapack import dposv as _dposv

from services.common.qp import Problem, SolverPool

# cons(x) -> (g: list[float], J, n_eq): equalities g[:n_eq] = 0, inequalities g[n_eq:] ≥ 0; J = ∂g/∂x as an
# (n_eq + n_in, n) array, a flat row-major list, or a function returning either (lazy).
Constraints = Callable[[np.ndarray], tuple[list, np.ndarray, int]]


_EYE = {n: np.asfortranarray(np.eye(n)) for n in range(1, 21)}
_dot = np.dot


@dataclass
class ProjectionStats:
    calls: int = 0
    iterations: int = 0
    qp_calls: int = 0
    qp_failures: int = 0
    active_set_solves: int = 0  # inequality cases solved by closed-form active-set enumeration
    unconverged: int = 0        # projections left with a violation above 1e-6
    max_violation: float = 0.0  # of the last projection
    skipped: int = 0            # calls whose input already satisfied every constraint to tol (no QP)


def spd_solve(M: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """M⁻¹ rhs for a small SPD M via LAPACK dposv (numpy's general solve costs 4× more here)."""
    _, sol, info = _dposv(M, rhs)
    if info != 0:
        raise np.linalg.LinAlgError(f"matrix not positive definite (dposv info {info})")
    return sol


def _violation(g: list, n_eq: int, active: list) -> float:
    """max |equality|, |active inequality|, inequality shortfall (Python floats: tiny arrays)."""
    v = 0.0
    for i, e in enumerate(g):
        if i < n_eq or active[i - n_eq]:
            e = abs(e)
        else:
            e = -e
        if e > v:
            v = e
    return v


def chol_solve(M: list, b: list) -> list:
    """M⁻¹ b for a small SPD M (rows as lists, n ≤ ~6) by a closed-form Cholesky in Python floats.

    For the projection's 1×1 to 6×6 KKT systems a LAPACK call costs more than the arithmetic.  Raises
    ``LinAlgError`` when a pivot is not positive, as ``dposv`` does.
    """
    n = len(b)
    if n == 1:
        d = M[0][0]
        if not d > 0.0:
            raise np.linalg.LinAlgError("matrix not positive definite")
        return [b[0] / d]
    if n == 2:
        a, c = M[0][0], M[1][1]
        bb = M[1][0]
        det = a * c - bb * bb
        if not (a > 0.0 and det > 0.0):
            raise np.linalg.LinAlgError("matrix not positive definite")
        return [(c * b[0] - bb * b[1]) / det, (a * b[1] - bb * b[0]) / det]
    if n == 3 or n == 4:               # unrolled: the stance case (4 equalities) runs at every toe step
        r0, r1, r2 = M[0], M[1], M[2]
        d = r0[0]
        if not d > 0.0:
            raise np.linalg.LinAlgError("matrix not positive definite")
        l00 = math.sqrt(d)
        l10, l20 = r1[0] / l00, r2[0] / l00
        d = r1[1] - l10 * l10
        if not d > 0.0:
            raise np.linalg.LinAlgError("matrix not positive definite")
        l11 = math.sqrt(d)
        l21 = (r2[1] - l20 * l10) / l11
        d = r2[2] - l20 * l20 - l21 * l21
        if not d > 0.0:
            raise np.linalg.LinAlgError("matrix not positive definite")
        l22 = math.sqrt(d)
        y0 = b[0] / l00
        y1 = (b[1] - l10 * y0) / l11
        y2 = (b[2] - l20 * y0 - l21 * y1) / l22
        if n == 3:
            x2 = y2 / l22
        else:
            r3 = M[3]
            l30 = r3[0] / l00
            l31 = (r3[1] - l30 * l10) / l11
            l32 = (r3[2] - l30 * l20 - l31 * l21) / l22
            d = r3[3] - l30 * l30 - l31 * l31 - l32 * l32
            if not d > 0.0:
                raise np.linalg.LinAlgError("matrix not positive definite")
            l33 = math.sqrt(d)
            x3 = (b[3] - l30 * y0 - l31 * y1 - l32 * y2) / l33 / l33
            x2 = (y2 - l32 * x3) / l22
        x1 = (y1 - l21 * x2 - (l31 * x3 if n == 4 else 0.0)) / l11
        x0 = (y0 - l10 * x1 - l20 * x2 - (l30 * x3 if n == 4 else 0.0)) / l00
        return [x0, x1, x2] if n == 3 else [x0, x1, x2, x3]
    L = [[0.0] * n for _ in range(n)]
    for j in range(n):
        Lj = L[j]
        d = M[j][j]
        for k in range(j):
            d -= Lj[k] * Lj[k]
        if not d > 0.0:
            raise np.linalg.LinAlgError("matrix not positive definite")
        d = math.sqrt(d)
        Lj[j] = d
        for i in range(j + 1, n):
            Li = L[i]
            v = M[i][j]
            for k in range(j):
                v -= Li[k] * Lj[k]
            Li[j] = v / d
    y = [0.0] * n
    for i in range(n):                     # L y = b
        Li = L[i]
        v = b[i]
        for k in range(i):
            v -= Li[k] * y[k]
        y[i] = v / Li[i]
    for i in range(n - 1, -1, -1):         # Lᵀ x = y
        v = y[i]
        for k in range(i + 1, n):
            v -= L[k][i] * y[k]
        y[i] = v / L[i][i]
    return y


def _matrix(J, n: int) -> np.ndarray:
    """∂g/∂x as an (n, dim) array: cons may return it as an array, a flat row-major list, or a function
    returning either (evaluated only when the projection needs the Jacobian)."""
    if callable(J):
        J = J()
    if isinstance(J, np.ndarray) and J.ndim == 2:
        return J
    return np.array(J, dtype=float).reshape(n, -1)


class Projector:
    """Projects an EKF estimate onto the constraints of eqs. 16–20 (eqs. 21–23)."""

    def __init__(self, tol: float = 5e-10, max_iter: int = 8, unit_block: slice | None = None,
                 solver: str = "kkt"):
        if solver not in ("kkt", "piqp"):
            raise ValueError(f"solver {solver!r}: expected 'kkt' or 'piqp'")
        self.solver = solver
        self.tol = tol
        self.max_iter = max_iter
        # A block of x that must be a unit vector (the quaternion): each iterate is renormalised, the
        # exact Σ⁻¹-nearest fix of eq. 16 when Σ has (almost) no variance along it.
        self.unit_block = unit_block
        # P = I and c = 0 never change: after a shape's first set-up only A, b, G and h are handed over
        self.pool = SolverPool(eps=1e-11, max_iter=None, preconditioner_iter=None, reuse="update")
        self.stats = ProjectionStats()

    @staticmethod
    def piqp_problem(x_hat, Sigma, A, b, G, h) -> tuple[np.ndarray, Problem]:
        """The whitened QP of :meth:`_piqp`, rows equilibrated: L (Σ = L Lᵀ) and
        min ½‖y‖² s.t. (A L) y = b − A x̂, (G L) y ≤ h − G x̂."""
        L = np.linalg.cholesky(Sigma)
        Aw, bw = A @ L, b - A @ x_hat
        Gw, hw = G @ L, h - G @ x_hat
        # Row equilibration: Σ is nearly singular along q itself (the unit-norm direction), so the
        # whitened rows differ in scale by 1e6 and piqp reports them infeasible unless scaled.
        sa = 1.0 / np.linalg.norm(Aw, axis=1)
        sg = 1.0 / np.linalg.norm(Gw, axis=1)
        n = x_hat.size
        return L, Problem(_EYE[n], np.zeros(n), np.asfortranarray(Aw * sa[:, None]), bw * sa,
                          np.asfortranarray(Gw * sg[:, None]), None, hw * sg)

    def _piqp(self, x_hat, Sigma, A, b, G, h):
        """min ‖y‖² s.t. A(x̂ + L y) = b, G(x̂ + L y) ≤ h, x = x̂ + L y; returns x or None."""
        L, prob = self.piqp_problem(x_hat, Sigma, A, b, G, h)
        sol = self.pool.solve(prob)
        self.stats.qp_calls += 1
        if not sol.ok:
            self.stats.qp_failures += 1
            return None
        return x_hat + L @ sol.x

    def _active_set(self, x_hat, SJt, JSJ, g, n_eq, lin):
        """Exact solution of the linearised QP by active-set enumeration (two inequalities: at most
        three more KKT solves), or None when no candidate satisfies the KKT conditions (then piqp).

        ``SJt`` = Σ Jᵀ and ``JSJ`` = J Σ Jᵀ (lists) over every constraint row: each candidate's
        A Σ Aᵀ is a sub-block of JSJ and its Σ Aᵀ a subset of SJt's columns.
        """
        n_in = len(g) - n_eq
        tol = self.tol
        viol = [i for i in range(n_in) if lin[i] < -tol]
        cands = [[i] for i in viol] + ([list(range(n_in))] if n_in > 1 else [])
        cands += [[i] for i in range(n_in) if i not in viol]
        for act in cands:
            rows = list(range(n_eq)) + [n_eq + i for i in act]
            try:
                lam = chol_solve([[JSJ[i][j] for j in rows] for i in rows], [g[i] for i in rows])
            except np.linalg.LinAlgError:
                continue                    # dependent rows (e.g. toe and heel at once on a flat foot)
            # valid: active multipliers have the sign of g ≥ 0 (λ ≤ 0 here), inactive rows hold
            if any(lam[n_eq + k] > 1e-12 for k in range(len(act))):
                continue
            ok = True
            for i in range(n_in):
                if i in act:
                    continue
                r = JSJ[n_eq + i]
                li = g[n_eq + i]
                for k, j in enumerate(rows):
                    li -= r[j] * lam[k]
                if li < -tol:
                    ok = False
                    break
            if ok:
                self.stats.active_set_solves += 1
                return x_hat - _dot(SJt[:, rows], np.array(lam, float)), [i in act for i in range(n_in)]
        return None

    def _kkt(self, x_hat, Sigma, A, r):
        """x̂ − Σ Aᵀ (A Σ Aᵀ)⁻¹ r: the Σ⁻¹-nearest point to x̂ with A (x − x̂) = −r."""
        SAt = _dot(Sigma, A.T)
        return x_hat - _dot(SAt, np.array(chol_solve(_dot(A, SAt).tolist(), list(r)), float))

    def project(self, x_hat: np.ndarray, Sigma: np.ndarray, cons: Constraints) -> np.ndarray:
        """Feasible point nearest to x̂ in the Σ⁻¹ metric (eq. 21).

        ``cons(x)`` returns (g, J, n_eq); J may be an (n, dim) array, a flat row-major list, or a function
        returning one (the Newton check of phase 2 usually needs g only).  When x̂
        already satisfies every constraint to ``tol`` it is returned as it is (no QP; ``stats.skipped``).
        """
        st = self.stats
        st.calls += 1
        tol = self.tol
        g, J, n_eq = cons(x_hat)
        n = len(g)
        n_in = n - n_eq
        active = [False] * n_in
        viol = _violation(g, n_eq, active)
        if viol <= tol:
            st.skipped += 1
            st.max_violation = viol
            return x_hat

        # ---- phase 1: the QP of eqs. 21–23 with the constraints linearised at x̂ (the paper's single solve).
        # One Σ Jᵀ and J Σ Jᵀ over all rows serve the equality-only KKT solution and every active set.
        J = _matrix(J, n)
        SJt = _dot(Sigma, J.T)                   # (np.dot: less call overhead than @ on tiny arrays)
        JSJ = _dot(J, SJt).tolist()
        lam = chol_solve([r[:n_eq] for r in JSJ[:n_eq]], g[:n_eq])
        x = x_hat - _dot(SJt, np.array(lam + [0.0] * n_in, float))
        lin = []
        for i in range(n_eq, n):                 # the inequalities at x, linearised: g + J (x − x̂)
            r = JSJ[i]
            v = g[i]
            for k in range(n_eq):
                v -= r[k] * lam[k]
            lin.append(v)
        if any(v < -tol for v in lin):
            found = self._active_set(x_hat, SJt, JSJ, g, n_eq, lin) if self.solver == "kkt" else None
            x_qp = None
            if found is None:
                g_eq = np.array(g[:n_eq])
                J_in = J[n_eq:]
                g_in = np.array(g[n_eq:])
                x_qp = self._piqp(x_hat, Sigma, J[:n_eq], J[:n_eq] @ x_hat - g_eq, -J_in, g_in - J_in @ x_hat)
            if found is not None:
                x, active = found
            elif x_qp is not None:
                x = x_qp
                lin = (g_in + J_in @ (x - x_hat)).tolist()
                active = [v < 1e-7 for v in lin]
            else:
                # piqp failed: hold every violated inequality as an equality (the safe side).
                active = [v < 0 for v in lin]
                rows = list(range(n_eq)) + [n_eq + i for i in range(n_in) if active[i]]
                lam = chol_solve([[JSJ[i][j] for j in rows] for i in rows], [g[i] for i in rows])
                x = x_hat - _dot(SJt[:, rows], np.array(lam, float))

        # ---- phase 2: Newton steps onto the nonlinear constraints (active inequalities held at 0), each
        # the Σ⁻¹-smallest correction from the current point; quadratic, and second order in size.
        ub = self.unit_block
        if ub is not None:
            u0, u1, _ = ub.indices(x.size)
        best_v, best_x = math.inf, x
        it = 0
        while True:
            if ub is not None:
                xl = x.tolist()
                n2 = sum(v * v for v in xl[u0:u1])
                s = 1.0 / math.sqrt(n2) if 0.0 < n2 < math.inf else math.nan
                xl[u0:u1] = [v * s for v in xl[u0:u1]]
                x = np.array(xl, float)
            g, J, n_eq = cons(x)
            for i in range(n_in):
                if not active[i] and g[n_eq + i] < -tol:
                    active[i] = True
            viol = _violation(g, n_eq, active)
            if viol < best_v:
                best_v, best_x = viol, x
            if viol <= tol or it >= self.max_iter:
                break
            it += 1
            J = _matrix(J, n)
            if any(active):
                rows = list(range(n_eq)) + [n_eq + i for i in range(n_in) if active[i]]
                x = self._kkt(x, Sigma, J[rows], [g[i] for i in rows])
            else:
                x = self._kkt(x, Sigma, J[:n_eq], g[:n_eq])
        st.iterations += it
        st.max_violation = best_v
        if best_v > 1e-6:
            st.unconverged += 1
        return best_x
