"""What piqp guarantees about a solve, and the distance between two solves that this implies.

piqp (an interior-point method) stops with ``PIQP_SOLVED`` when, on the problem

    min ½ xᵀP x + cᵀx   s.t.   A x = b,   h_l ≤ G x ≤ h_u,   x_l ≤ x,

its iterate (x, y, z_l, z_u, z_bl) meets three tests (piqp's ``settings`` and ``result.info``):

* primal residual  ‖r_p‖∞ < ε_abs, or ‖r_p‖∞ / s_p < ε_rel,
* dual residual    ‖r_d‖∞ = ‖P x + c + Aᵀy + Gᵀ(z_u − z_l) − z_bl‖∞ < ε_abs, or ‖r_d‖∞ / s_d < ε_rel,
* duality gap      |f(x) − d(y, z)| < ε_gap,abs, or gap / s_g < ε_gap,rel,

where the scales s (≥ 1) are the largest norms of the terms in each sum (piqp reports each
residual and its relative form, ``primal_res`` and ``primal_res_rel`` and so on, so the threshold
in absolute units is max(ε_abs, ε_rel · s)).

Nothing tighter is promised, and which ε-solution comes out depends on every rounding on the way
(instruction set, BLAS, the order of a sum): two correct builds, or one build on two CPUs, may
return any two points of that set.  How large is the set?  For the Lagrangian
L(x) = f(x) + yᵀ(Ax − b) + z_uᵀ(Gx − h_u) − z_lᵀ(Gx − h_l) − z_blᵀ(x − x_l), with z ≥ 0, L is
μ-strongly convex on the equality-feasible subspace (μ = λ_min(ZᵀPZ), Z a basis of null(A)) and
∇L(x̂) = r_d, so for the optimum x*

    f(x*) ≥ L(x*) ≥ L(x̂) + r_dᵀ(x* − x̂) + ½ μ ‖x* − x̂‖²,   L(x̂) = d(y, z) + r_dᵀx̂,

and with f(x*) ≤ f(x̂) + ‖λ‖₁‖r_p‖∞ (the multipliers price the infeasibility to first order):

    ‖x̂ − x*‖² ≤ (2/μ) · (gap + ‖r_d‖₂ ‖x*‖₂ + ‖λ‖₁ ‖r_p‖∞)                      (*)

:func:`distance_bound` evaluates (*) with each residual at its *threshold* (what any accepted solve
may have, not what this one happened to have), so two accepted solves of one problem lie within
2 × (*) of each other; the equality projection after the solve
(:func:`services.common.qp.project_onto_equalities`) is an affine projection and cannot increase it.

A solve is *at a tie* (:func:`at_tie`) when piqp's accept/reject decision is not determined by the
problem: its final residuals are within a factor :data:`TIE_BAND` of the thresholds on the side
that decided it (accepted with a residual above threshold / ``TIE_BAND``, or stopped at the
iteration limit with every residual below ``TIE_BAND`` × threshold).  Another build may then decide
the other way, and a status that follows from it is no evidence of a change.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TIE_BAND = 10.0


@dataclass
class Solve:
    """One captured piqp solve: the problem, piqp's iterate and its termination data."""

    prob: object
    status: str
    x: np.ndarray
    y: np.ndarray
    z_l: np.ndarray
    z_u: np.ndarray
    z_bl: np.ndarray
    iterations: int
    info: dict
    eps: dict

    @classmethod
    def capture(cls, solver_settings, prob, res, status: str) -> "Solve":
        i = res.info
        info = {k: float(getattr(i, k)) for k in ("primal_res", "dual_res", "duality_gap", "primal_res_rel",
                                                  "dual_res_rel", "duality_gap_rel", "primal_obj", "dual_obj")}
        s = solver_settings
        eps = {"abs": s.eps_abs, "rel": s.eps_rel, "gap_abs": s.eps_duality_gap_abs,
               "gap_rel": s.eps_duality_gap_rel, "max_iter": s.max_iter}
        return cls(prob, status, np.array(res.x), np.array(res.y), np.array(res.z_l), np.array(res.z_u),
                   np.array(res.z_bl), int(i.iter), info, eps)

    @property
    def solved(self) -> bool:
        return self.status == "PIQP_SOLVED"

    _TESTS = (("primal_res", "abs", "rel"), ("dual_res", "abs", "rel"), ("duality_gap", "gap_abs", "gap_rel"))

    def thresholds(self) -> dict:
        """piqp's acceptance thresholds for this problem, in absolute units (the module docstring)."""
        out = {}
        for k, ea, er in self._TESTS:
            res, rel = self.info[k], self.info[k + "_rel"]
            scale = res / rel if rel > 0 and res > 0 else 1.0
            out[k] = max(self.eps[ea], self.eps[er] * max(scale, 1.0))
        return out

    def ratios(self) -> dict:
        """piqp's final residuals over their thresholds (< 1: that test passed)."""
        th = self.thresholds()
        return {k: self.info[k] / th[k] for k in th}


def residuals(s: Solve) -> dict:
    """The KKT residuals of a solve, recomputed here in numpy on the problem as the planner built it."""
    p = s.prob
    x = s.x
    zl = np.where(np.isfinite(p.h_l), s.z_l, 0.0) if p.h_l is not None else np.zeros_like(s.z_u)
    zu = np.where(np.isfinite(p.h_u), s.z_u, 0.0)
    zbl = np.where(np.isfinite(p.x_l), s.z_bl, 0.0) if p.x_l is not None else np.zeros_like(x)
    gx = p.G @ x
    viol = [np.abs(p.A @ x - p.b), np.maximum(gx - p.h_u, 0.0)]
    if p.h_l is not None:
        viol.append(np.maximum(p.h_l - gx, 0.0))
    if p.x_l is not None:
        viol.append(np.maximum(p.x_l - x, 0.0))
    primal = float(max((float(np.max(v, initial=0.0)) for v in viol)))
    dual = float(np.max(np.abs(p.P @ x + p.c + p.A.T @ s.y + p.G.T @ (zu - zl) - zbl), initial=0.0))
    return {"primal_res": primal, "dual_res": dual, "multipliers_min": float(min(zl.min(initial=0), zu.min(initial=0),
                                                                                 zbl.min(initial=0)))}


def strong_convexity(prob) -> float:
    """μ = λ_min(ZᵀPZ), Z an orthonormal basis of null(A): P's curvature on the equality-feasible set."""
    P, A = prob.P, prob.A
    if A.shape[0]:
        _, sv, vt = np.linalg.svd(A)
        rank = int((sv > sv[0] * 1e-12).sum())
        Z = vt[rank:].T
        return float(np.linalg.eigvalsh(Z.T @ P @ Z)[0])
    return float(np.linalg.eigvalsh(P)[0])


def distance_bound(s: Solve) -> float:
    """(*) of the module docstring at piqp's thresholds: how far any accepted solve of this problem
    may lie from its optimum (2-norm, in the problem's variables: rad for the spline coefficients)."""
    th = s.thresholds()
    n = s.x.size
    lam = float(np.abs(s.y).sum() + np.abs(np.nan_to_num(s.z_l, posinf=0, neginf=0)).sum()
                + np.abs(np.nan_to_num(s.z_u, posinf=0, neginf=0)).sum()
                + np.abs(np.nan_to_num(s.z_bl, posinf=0, neginf=0)).sum())
    budget = (th["duality_gap"] + math.sqrt(n) * th["dual_res"] * float(np.linalg.norm(s.x))
              + lam * th["primal_res"])
    mu = strong_convexity(s.prob)
    return math.sqrt(2.0 * budget / mu) if mu > 0 else math.inf


def at_tie(s: Solve) -> bool:
    """Whether piqp's accept/reject of this solve is within :data:`TIE_BAND` of going the other way."""
    r = s.ratios()
    if s.solved:
        return max(r.values()) > 1.0 / TIE_BAND
    return s.status == "PIQP_MAX_ITER_REACHED" and max(r.values()) < TIE_BAND


class Capture:
    """Collects every solve of a planner's :class:`~services.common.qp.SolverPool` (its ``on_solve`` hook)."""

    def __init__(self, pool):
        self.pool = pool
        self.solves: list[Solve] = []
        pool.on_solve = self._on

    def _on(self, prob, res, status):
        solver = self.pool.get(prob.shape)
        self.solves.append(Solve.capture(solver.settings, prob, res, status))

    def take(self) -> list[Solve]:
        out, self.solves = self.solves, []
        return out
