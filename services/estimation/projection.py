"""Constraint projection of the EKF mean (paper eqs. 16–23, after Gupta and Hauser).

The QP of eq. 21,

    x_proj = argmin (x − x̂)ᵀ Σ⁻¹ (x − x̂)   s.t.  A_eq x = b_eq (22),  A_ineq x ≤ b_ineq (23, erratum),

with the constraints linearised at x̂, is the paper's single solve (phase 1).
Design choice, for the 150 µs step budget:

* with only equalities (and inequalities that stay satisfied) the QP has the
  closed-form KKT solution ``x = x̂ − Σ Aᵀ (A Σ Aᵀ)⁻¹ (A x̂ − b)``, which needs
  no Σ⁻¹ at all (one 2×2 to 4×4 Cholesky);
* when an inequality (toe / heel above the ground, eqs. 19–20) would be
  violated, the QP is still solved exactly: with two inequalities the
  active-set candidates can be enumerated (≤ 3 more closed-form KKT solves,
  each checked for the multiplier signs of eq. 23 and the other inequality).
  Measured on this machine a piqp call made those steps ~2.7× as expensive as
  the others, and they are ~8 % (flat foot in stance), so they set the p99.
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
at 1 kHz), so phase 2 usually takes one step and moves the estimate by that
much.  With a unit-quaternion block every iterate is renormalised: the radial
move is the exact Σ⁻¹-nearest fix of eq. 16 when Σ q ≈ 0, as the EKF keeps it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import piqp
from scipy.linalg.lapack import dposv as _dposv

# cons(x) -> (g: list[float], J: ndarray (n_eq + n_in, n), n_eq): equalities g[:n_eq] = 0,
# inequalities g[n_eq:] ≥ 0.
Constraints = Callable[[np.ndarray], tuple[list, np.ndarray, int]]


_EYE = {n: np.asfortranarray(np.eye(n)) for n in range(1, 21)}


@dataclass
class ProjectionStats:
    calls: int = 0
    iterations: int = 0
    qp_calls: int = 0
    qp_failures: int = 0
    active_set_solves: int = 0  # inequality cases solved by closed-form active-set enumeration
    unconverged: int = 0        # projections left with a violation above 1e-6
    max_violation: float = 0.0  # of the last projection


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
        self._solvers: dict[tuple[int, int, int], piqp.DenseSolver] = {}
        self.stats = ProjectionStats()

    def _piqp(self, x_hat, Sigma, A, b, G, h):
        """min ‖y‖² s.t. A(x̂ + L y) = b, G(x̂ + L y) ≤ h, x = x̂ + L y; returns x or None."""
        n = x_hat.size
        L = np.linalg.cholesky(Sigma)
        Aw, bw = A @ L, b - A @ x_hat
        Gw, hw = G @ L, h - G @ x_hat
        # Row equilibration: Σ is nearly singular along q itself (the unit-norm direction), so the
        # whitened rows differ in scale by 1e6 and piqp reports them infeasible unless scaled.
        sa = 1.0 / np.linalg.norm(Aw, axis=1)
        sg = 1.0 / np.linalg.norm(Gw, axis=1)
        Af, ba = np.asfortranarray(Aw * sa[:, None]), bw * sa
        Gf, hg = np.asfortranarray(Gw * sg[:, None]), hw * sg
        dims = (n, A.shape[0], G.shape[0])
        solver = self._solvers.get(dims)
        # h_u by keyword: the sixth positional argument is the lower bound (NOTES.md).
        if solver is None:
            solver = piqp.DenseSolver()
            solver.settings.eps_abs = 1e-11
            solver.settings.eps_rel = 1e-11
            solver.setup(_EYE[n], np.zeros(n), Af, ba, Gf, h_u=hg)
            self._solvers[dims] = solver
        else:
            # same dimensions: update() skips the allocation of setup() (piqp has no warm start)
            solver.update(A=Af, b=ba, G=Gf, h_u=hg)
        status = solver.solve()
        self.stats.qp_calls += 1
        if status != piqp.PIQP_SOLVED:
            self.stats.qp_failures += 1
            return None
        return x_hat + L @ np.asarray(solver.result.x)

    def _active_set(self, x_hat, Sigma, g, J, n_eq, lin):
        """Exact solution of the linearised QP by active-set enumeration (two inequalities: at most
        three more KKT solves), or None when no candidate satisfies the KKT conditions (then piqp)."""
        n_in = len(g) - n_eq
        viol = [i for i in range(n_in) if lin[i] < -self.tol]
        cands = [[i] for i in viol] + ([list(range(n_in))] if n_in > 1 else [])
        cands += [[i] for i in range(n_in) if i not in viol]
        J_in = J[n_eq:]
        g_in = g[n_eq:]
        for act in cands:
            rows = list(range(n_eq)) + [n_eq + i for i in act]
            A = J[rows]
            SAt = Sigma @ A.T
            try:
                lam = spd_solve(A @ SAt, np.array([g[i] for i in rows]))
            except np.linalg.LinAlgError:
                continue                    # dependent rows (e.g. toe and heel at once on a flat foot)
            # valid: active multipliers have the sign of g ≥ 0 (λ ≤ 0 here), inactive rows hold
            if any(lam[n_eq + k] > 1e-12 for k in range(len(act))):
                continue
            x = x_hat - SAt @ lam
            li = (np.array(g_in) + J_in @ (x - x_hat)).tolist()
            if all(li[i] >= -self.tol for i in range(n_in) if i not in act):
                self.stats.active_set_solves += 1
                return x, [i in act for i in range(n_in)]
        return None

    def _kkt(self, x_hat, Sigma, A, r):
        """x̂ − Σ Aᵀ (A Σ Aᵀ)⁻¹ r: the Σ⁻¹-nearest point to x̂ with A (x − x̂) = −r."""
        SAt = Sigma @ A.T
        return x_hat - SAt @ spd_solve(A @ SAt, r)

    def project(self, x_hat: np.ndarray, Sigma: np.ndarray, cons: Constraints) -> np.ndarray:
        """Feasible point nearest to x̂ in the Σ⁻¹ metric (eq. 21)."""
        st = self.stats
        st.calls += 1
        g, J, n_eq = cons(x_hat)
        n_in = len(g) - n_eq
        active = [False] * n_in
        viol = _violation(g, n_eq, active)
        if viol <= self.tol:
            st.max_violation = viol
            return x_hat

        # ---- phase 1: the QP of eqs. 21–23 with the constraints linearised at x̂ (the paper's single solve)
        g_eq = np.array(g[:n_eq])
        x = self._kkt(x_hat, Sigma, J[:n_eq], g_eq)
        J_in = J[n_eq:]
        g_in = np.array(g[n_eq:])
        lin = (g_in + J_in @ (x - x_hat)).tolist()
        if any(v < -self.tol for v in lin):
            found = self._active_set(x_hat, Sigma, g, J, n_eq, lin) if self.solver == "kkt" else None
            x_qp = None
            if found is None:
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
                x = self._kkt(x_hat, Sigma, J[rows], np.array([g[i] for i in rows]))

        # ---- phase 2: Newton steps onto the nonlinear constraints (active inequalities held at 0), each
        # the Σ⁻¹-smallest correction from the current point; quadratic, and second order in size.
        best = (math.inf, x)
        it = 0
        while True:
            if self.unit_block is not None:
                x = x.copy()
                u = x[self.unit_block]
                x[self.unit_block] = u / math.sqrt(float(u @ u))
            g, J, n_eq = cons(x)
            for i in range(n_in):
                if not active[i] and g[n_eq + i] < -self.tol:
                    active[i] = True
            viol = _violation(g, n_eq, active)
            if viol < best[0]:
                best = (viol, x)
            if viol <= self.tol or it >= self.max_iter:
                break
            it += 1
            rows = list(range(n_eq)) + [n_eq + i for i in range(n_in) if active[i]]
            x = self._kkt(x, Sigma, J[rows] if len(rows) > n_eq else J[:n_eq], np.array([g[i] for i in rows]))
        st.iterations += it
        viol, x = best
        st.max_violation = viol
        if viol > 1e-6:
            st.unconverged += 1
        return x
