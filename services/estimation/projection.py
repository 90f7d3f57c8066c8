"""Constraint projection of the EKF mean (paper eqs. 16–23, after Gupta and Hauser).

The QP of eq. 21,

    x_proj = argmin (x − x̂)ᵀ Σ⁻¹ (x − x̂)   s.t.  A_eq x = b_eq (22),  A_ineq x ≤ b_ineq (23, erratum),

is solved with the constraints linearised at the current iterate.  Design
choice, for the 150 µs step budget:

* with only equalities (and inequalities that stay satisfied) the QP has the
  closed-form KKT solution ``x = x̂ − Σ Aᵀ (A Σ Aᵀ)⁻¹ (A x̂ − b)``, which needs
  no Σ⁻¹ at all (one 2×2 to 6×6 Cholesky);
* only when an inequality (toe / heel above the ground, eqs. 19–20) would be
  violated is piqp called, on the whitened problem ``x = x̂ + L y`` (Σ = L Lᵀ),
  whose Hessian is the identity: better conditioned than Σ⁻¹ and no inverse.
  piqp's solution fixes the active set; the inequalities it makes tight are
  then kept as equalities (and dropped again if their multiplier turns
  negative).

The paper linearises once.  We then take chord steps (the same factorised
A Σ Aᵀ, the constraints re-evaluated) until the *nonlinear* constraints hold to
``tol`` (5e-10), so the published estimate is feasible to 1e-9 — unit
quaternion, zero yaw, toe x, y = 0, toe and heel z ≥ 0 — not only to first
order.  The first step's residual is second order in the correction (≈1e-8
at 1 kHz); one or two chord steps bring it below ``tol``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import piqp
from scipy.linalg.lapack import dposv as _dposv, dpotrf as _dpotrf, dpotrs as _dpotrs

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

    def __init__(self, tol: float = 5e-10, max_iter: int = 8):
        self.tol = tol
        self.max_iter = max_iter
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
        solver = piqp.DenseSolver()
        solver.settings.eps_abs = 1e-11
        solver.settings.eps_rel = 1e-11
        # h_u by keyword: the sixth positional argument is the lower bound (NOTES.md).
        solver.setup(_EYE[n], np.zeros(n), np.asfortranarray(Aw * sa[:, None]), bw * sa,
                     np.asfortranarray(Gw * sg[:, None]), h_u=hw * sg)
        status = solver.solve()
        self.stats.qp_calls += 1
        if status != piqp.PIQP_SOLVED:
            self.stats.qp_failures += 1
            return None
        return x_hat + L @ np.asarray(solver.result.x)

    def project(self, x_hat: np.ndarray, Sigma: np.ndarray, cons: Constraints) -> np.ndarray:
        """Feasible point nearest to x̂ in the Σ⁻¹ metric (eq. 21)."""
        st = self.stats
        st.calls += 1
        x = x_hat
        g, J, n_eq = cons(x)
        n_in = len(g) - n_eq
        active = [False] * n_in
        rows = None          # rows of the factorised A Σ Aᵀ (None: refactorise)
        SAt = chol = None
        lam = None
        it = 0
        viol = _violation(g, n_eq, active)
        best = (viol, x, g)
        while it < self.max_iter:
            if viol <= self.tol:
                break
            it += 1
            want = list(range(n_eq)) + [n_eq + i for i in range(n_in) if active[i]]
            gr = np.array([g[i] for i in want])
            if rows != want:
                A = J[:n_eq] if len(want) == n_eq else J[want]
                SAt = Sigma @ A.T
                chol, info = _dpotrf(A @ SAt, lower=1)
                if info != 0:
                    raise np.linalg.LinAlgError("A Σ Aᵀ not positive definite")
                rows = want
                # KKT from x̂ with the constraints linearised at x: A x' = A x − g
                lam, _ = _dpotrs(chol, A @ (x_hat - x) + gr, lower=1)
                x_new = x_hat - SAt @ lam
            else:
                # chord step: same factorisation, constraints re-evaluated at x
                dlam, _ = _dpotrs(chol, gr, lower=1)
                lam = lam + dlam
                x_new = x - SAt @ dlam
            # An active inequality g ≥ 0 enters as the row for g = 0; its multiplier for −g ≤ 0 is −λ,
            # which must be ≥ 0: a positive λ means the constraint wants to leave the active set.
            if len(want) > n_eq:
                lam_l = lam.tolist()
                leaving = [j - n_eq for k, j in enumerate(want) if k >= n_eq and lam_l[k] > 1e-12]
                if leaving:
                    for i in leaving:
                        active[i] = False
                    rows = None
                    viol = _violation(g, n_eq, active)
                    continue
            # would an inactive inequality be violated (to first order) at x_new?
            lin = (J[n_eq:] @ (x_new - x)).tolist()
            viol_in = [g[n_eq + i] + lin[i] for i in range(n_in)]
            if any(v < -self.tol and not active[i] for i, v in enumerate(viol_in)):
                Jin = J[n_eq:]
                x_qp = self._piqp(x_hat, Sigma, J[:n_eq], J[:n_eq] @ x - np.array(g[:n_eq]),
                                  -Jin, np.array(g[n_eq:]) - Jin @ x)
                if x_qp is None:
                    # piqp failed: hold every violated inequality as an equality (the safe side).
                    for i, v in enumerate(viol_in):
                        if v < 0:
                            active[i] = True
                    rows = None
                    viol = _violation(g, n_eq, active)
                    continue
                lin = (Jin @ (x_qp - x)).tolist()
                for i in range(n_in):
                    if g[n_eq + i] + lin[i] < 1e-7:
                        active[i] = True
                rows = None
                x_new = x_qp
            x = x_new
            g, J, n_eq = cons(x)
            v = _violation(g, n_eq, active)
            if v > 0.25 * viol:
                rows = None          # the chord step is not contracting: re-linearise (full KKT)
            if v < best[0]:
                best = (v, x, g)
            viol = v
        st.iterations += it
        v, x, g = best if best[0] < viol else (viol, x, g)
        st.max_violation = v
        if v > 1e-6:
            st.unconverged += 1
        return x
