"""The spline QP of paper eqs. 30–47, solved with piqp.

Each joint is three quintic segments (eqs. 30–33), each in its own normalised
time τ = (t − T_i)/ΔT_i, so the 18 coefficients of a joint are all of order
"one angle" and the QP stays well conditioned (NOTES.md).

In the style of mink, every piece of the problem is a small object that
contributes rows, and :class:`SplineQP` stacks them:

* costs (eq. 34): :class:`AngleCost` (∫ (θ − θ_ref)² dt, θ_ref = 0 in the paper)
  and :class:`JerkCost` (w ∫ θ'''² dt), both made dimensionless with the swing
  duration D so w is a plain number;
* equalities: :class:`InitialState` (eqs. 39–41), :class:`FinalState`
  (eqs. 42–44), :class:`Continuity` (C² at the interior knots, eqs. 45–47);
* inequalities, two-sided lo ≤ G x ≤ hi at the sample times:
  :class:`AngleBounds` (eqs. 35–36), :class:`VelocityLimits` (eqs. 37–38) and,
  for the joint planner, :class:`LinearClearance` (toe/heel height linearised
  about the current plan).

An inequality marked ``soft`` gets one slack s ≥ 0 per row (lo − s ≤ Gx ≤ hi + s)
with a heavy quadratic + L1 penalty when :meth:`SplineQP.solve` is asked for a
soft solve: the fallback that moves the plan towards safety when the hard
problem is infeasible.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import piqp

from services.planning.spline import PiecewiseQuintic, basis

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_TAU = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W
_B0 = basis(_GL_TAU, 0)   # (8, 6)
_B3 = basis(_GL_TAU, 3)
_GRAM0 = (_B0.T * _GL_W) @ _B0          # integral over [0, 1] of b b^T
_GRAM3 = (_B3.T * _GL_W) @ _B3          # the same for the third derivative
_GL_WB0 = _B0 * _GL_W[:, None]          # for the integral of b ref
# basis(end, d) for d = 0..2 at tau = 0 and tau = 1, (3, 6) each
_END = {0: np.stack([basis(0.0, d) for d in range(3)]), 1: np.stack([basis(1.0, d) for d in range(3)])}
_POW = np.arange(6)


class _Unit:
    """Matrices of one knot pattern on a unit span, cached: with the knots and samples at fixed
    fractions of the remaining swing (the planner's case) every row and Gram matrix is a constant
    times a power of the span S, so a cycle only rescales them."""

    _cache: dict = {}

    @classmethod
    def get(cls, pattern: np.ndarray) -> "_Unit":
        key = pattern.tobytes()
        u = cls._cache.get(key)
        if u is None:
            if len(cls._cache) > 64:
                cls._cache.clear()
            u = cls._cache[key] = cls(pattern)
        return u

    def __init__(self, pattern: np.ndarray):
        self.knots = pattern
        self.dT = np.diff(pattern)
        self.K0 = np.kron(np.diag(self.dT), _GRAM0)                 # ∫ b bᵀ dt, span 1
        self.K3 = np.kron(np.diag(self.dT ** -5.0), _GRAM3)          # ∫ b''' b'''ᵀ dt, span 1
        self.gl_t = (pattern[:3, None] + _GL_TAU[None, :] * self.dT[:, None]).reshape(-1)
        self.gl_w = (self.dT[:, None] * _GL_W[None, :])              # (3, 8)
        # θ, θ̇, θ̈ rows at τ = 0 / 1 of each segment, span 1: (3 seg, 2 ends, 3 orders, 18)
        self.end = np.zeros((3, 2, 3, 18))
        for seg in range(3):
            for e in (0, 1):
                self.end[seg, e, :, 6 * seg:6 * seg + 6] = _END[e] / self.dT[seg] ** np.arange(3)[:, None]
        self.rows: dict = {}

    def sample_rows(self, u: np.ndarray, deriv: int) -> np.ndarray:
        key = (u.tobytes(), deriv)
        r = self.rows.get(key)
        if r is None:
            if len(self.rows) > 256:
                self.rows.clear()
            seg = np.minimum(np.maximum(np.searchsorted(self.knots, u, side="right") - 1, 0), 2)
            tau = (u - self.knots[seg]) / self.dT[seg]
            B = basis(tau, deriv) / self.dT[seg][:, None] ** deriv
            r = np.zeros((u.size, 18))
            r[np.arange(u.size)[:, None], 6 * seg[:, None] + _POW] = B
            self.rows[key] = r
        return r


@dataclass
class JointVar:
    """One joint's 3 × 6 τ-coefficients inside the QP vector x, at ``offset``."""

    name: str
    knots: np.ndarray      # (4,) swing time, s
    offset: int = 0

    SIZE = 18

    def __post_init__(self) -> None:
        self.knots = np.asarray(self.knots, float)
        if self.knots.shape != (4,) or np.any(np.diff(self.knots) <= 0) or not np.all(np.isfinite(self.knots)):
            raise ValueError(f"JointVar {self.name}: need 4 increasing finite knots, got {self.knots}")
        self.dT = np.diff(self.knots)
        self.t0 = float(self.knots[0])
        self.span = float(self.knots[3] - self.knots[0])
        # rounding makes equal patterns (e.g. uniform knots) share one cache entry
        self.unit = _Unit.get(np.round((self.knots - self.t0) / self.span, 12))
        self._cache: dict = {}

    @property
    def cols(self) -> slice:
        return slice(self.offset, self.offset + self.SIZE)

    def _place(self, block: np.ndarray, nx: int) -> np.ndarray:
        if nx == self.SIZE and self.offset == 0:
            return block
        out = np.zeros((block.shape[0], nx))
        out[:, self.cols] = block
        return out

    def rows(self, t, deriv: int, nx: int) -> np.ndarray:
        """Rows r with r·x = θ^(deriv)(t) (physical-time derivative), (len(t), nx)."""
        key = (id(t), deriv, nx)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is t:
            return hit[1]
        u = np.round((np.asarray(t, float).reshape(-1) - self.t0) / self.span, 12)
        r = self.unit.sample_rows(u, deriv)
        if deriv:
            r = r * self.span ** -deriv
        out = self._place(r, nx)
        self._cache[key] = (t, out)
        return out

    def end_rows(self, seg: int, end: int, nx: int) -> np.ndarray:
        """Rows for θ, θ̇, θ̈ at τ = end (0 or 1) of segment ``seg``, (3, nx)."""
        r = self.unit.end[seg, end] * (self.span ** -np.arange(3.0))[:, None]
        return self._place(r, nx)

    def spline(self, x: np.ndarray) -> PiecewiseQuintic:
        return PiecewiseQuintic(self.knots.copy(), np.asarray(x[self.cols], float).reshape(3, 6).copy())


# ------------------------------------------------------------------ costs
@dataclass
class AngleCost:
    """weight · (1/D) ∫ (θ − θ_ref)² dt over the plan (eq. 34's H_θ); ``ref`` maps t → rad."""

    var: JointVar
    duration: float
    ref: Callable[[np.ndarray], np.ndarray] | None = None
    weight: float = 1.0

    def terms(self, nx: int) -> tuple[np.ndarray, np.ndarray]:
        v = self.var
        s = 2 * self.weight * v.span / self.duration
        P = np.zeros((nx, nx))
        P[v.cols, v.cols] = s * v.unit.K0
        c = np.zeros(nx)
        if self.ref is not None:
            r = np.asarray(self.ref(v.t0 + v.span * v.unit.gl_t), float).reshape(3, -1)   # (3, 8)
            c[v.cols] = (-s * ((r * v.unit.gl_w) @ _B0)).reshape(-1)
        return P, c


@dataclass
class JerkCost:
    """w · (1/D) ∫ (D³ d³θ/dt³)² dt (eq. 34's jerk term), dimensionless in D."""

    var: JointVar
    duration: float
    weight: float

    def terms(self, nx: int) -> tuple[np.ndarray, np.ndarray]:
        v = self.var
        D = self.duration
        P = np.zeros((nx, nx))
        P[v.cols, v.cols] = (2 * self.weight * D ** 5 / v.span ** 5) * v.unit.K3
        return P, np.zeros(nx)


# ------------------------------------------------------------------ equalities
@dataclass
class InitialState:
    """Eqs. 39–41: θ, θ̇, θ̈ at T0 equal the current state."""

    var: JointVar
    state: Sequence[float]

    def equality(self, nx: int):
        return self.var.end_rows(0, 0, nx), np.asarray(self.state[:3], float)


@dataclass
class FinalState:
    """Eqs. 42–44: θ(T_F) = θ_F with zero velocity and acceleration."""

    var: JointVar
    theta: float

    def equality(self, nx: int):
        return self.var.end_rows(2, 1, nx), np.array([self.theta, 0.0, 0.0])


@dataclass
class Continuity:
    """Eqs. 45–47 and their counterparts at T2: C² joins of the three segments."""

    var: JointVar

    def equality(self, nx: int):
        v = self.var
        rows = np.vstack([v.end_rows(0, 1, nx) - v.end_rows(1, 0, nx),
                          v.end_rows(1, 1, nx) - v.end_rows(2, 0, nx)])
        return rows, np.zeros(6)


# ------------------------------------------------------------------ inequalities
@dataclass
class AngleBounds:
    """Eqs. 35–36 at the sample times: lo(t_k) ≤ θ(t_k) ≤ hi(t_k)."""

    var: JointVar
    ts: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    soft: bool = False
    penalty: float = 1e4       # per rad² of slack
    penalty_l1: float = 1e2    # per rad

    def inequality(self, nx: int):
        return self.var.rows(self.ts, 0, nx), np.asarray(self.lo, float), np.asarray(self.hi, float)


@dataclass
class VelocityLimits:
    """Eqs. 37–38 at the sample times: |θ̇(t_k)| ≤ θ̇_max."""

    var: JointVar
    ts: np.ndarray
    vmax: float
    soft: bool = False
    penalty: float = 1e4
    penalty_l1: float = 1e2

    def inequality(self, nx: int):
        n = np.size(self.ts)
        return self.var.rows(self.ts, 1, nx), np.full(n, -self.vmax), np.full(n, self.vmax)


@dataclass
class LinearClearance:
    """Toe or heel height, linearised about a plan, ≥ margin at the sample times (joint planner).

    z(θk, θa) ≈ z* + gk (θk − θk*) + ga (θa − θa*) ≥ m  ⇔  gk θk + ga θa ≥ m − z* + gk θk* + ga θa*.
    """

    knee: JointVar
    ankle: JointVar
    ts: np.ndarray
    gk: np.ndarray
    ga: np.ndarray
    rhs: np.ndarray
    soft: bool = True
    penalty: float = 1e6       # per m² of slack
    penalty_l1: float = 1e3    # per m

    def inequality(self, nx: int):
        G = self.gk[:, None] * self.knee.rows(self.ts, 0, nx) + self.ga[:, None] * self.ankle.rows(self.ts, 0, nx)
        return G, np.asarray(self.rhs, float), np.full(len(self.rhs), np.inf)


# ------------------------------------------------------------------ the problem
@dataclass
class QPSolution:
    x: np.ndarray | None
    status: str                 # "solved", or piqp's status name
    qp_ms: float                # time in piqp (setup + solve), ms
    soft: bool = False
    slack_max: float = 0.0
    eq_residual: float = float("nan")

    @property
    def ok(self) -> bool:
        return self.x is not None


class SplineQP:
    """Stack costs and constraints into one dense QP and solve it with piqp."""

    def __init__(self, nx: int, costs: Sequence, equalities: Sequence, inequalities: Sequence,
                 eps: float = 1e-8, max_iter: int = 60):
        self.nx = nx
        self.costs = list(costs)
        self.equalities = list(equalities)
        self.inequalities = list(inequalities)
        self.eps = eps
        self.max_iter = max_iter

    def matrices(self):
        nx = self.nx
        P = np.zeros((nx, nx))
        c = np.zeros(nx)
        for term in self.costs:
            p, q = term.terms(nx)
            P += p
            c += q
        eqs = [e.equality(nx) for e in self.equalities]
        A = np.vstack([a for a, _ in eqs]) if eqs else np.zeros((0, nx))
        b = np.concatenate([b for _, b in eqs]) if eqs else np.zeros(0)
        ineqs = [(g.inequality(nx), g) for g in self.inequalities]
        return P, c, A, b, ineqs

    def solve(self, soft: bool = False) -> QPSolution:
        """Solve; with ``soft`` the soft inequalities get penalised slacks."""
        P, c, A, b, ineqs = self.matrices()
        nx = self.nx
        soft_rows = [(G, lo, hi, con) for (G, lo, hi), con in ineqs if soft and con.soft]
        hard_rows = [(G, lo, hi) for (G, lo, hi), con in ineqs if not (soft and con.soft)]
        n_slack = sum(G.shape[0] for G, _, _, _ in soft_rows)
        n = nx + n_slack
        if n_slack:
            Pf = np.zeros((n, n))
            Pf[:nx, :nx] = P
            cf = np.zeros(n)
            cf[:nx] = c
        else:
            Pf, cf = P, c
        rows, lo_all, hi_all = [], [], []
        for G, lo, hi in hard_rows:
            rows.append(np.hstack([G, np.zeros((G.shape[0], n_slack))]) if n_slack else G)
            lo_all.append(lo)
            hi_all.append(hi)
        si = nx
        for G, lo, hi, con in soft_rows:
            m = G.shape[0]
            E = np.zeros((m, n_slack))
            E[np.arange(m), si - nx + np.arange(m)] = 1.0
            # θ + s ≥ lo and θ − s ≤ hi: one slack relaxes whichever side is violated
            rows.append(np.hstack([G, E]))
            lo_all.append(lo)
            hi_all.append(np.full(m, np.inf))
            has_hi = np.isfinite(hi)
            if has_hi.any():
                rows.append(np.hstack([G[has_hi], -E[has_hi]]))
                lo_all.append(np.full(int(has_hi.sum()), -np.inf))
                hi_all.append(hi[has_hi])
            idx = np.arange(si, si + m)
            Pf[idx, idx] = 2 * con.penalty
            cf[si:si + m] = con.penalty_l1
            si += m
        Af = np.hstack([A, np.zeros((A.shape[0], n_slack))]) if n_slack else A
        G_all = np.vstack(rows) if rows else np.zeros((0, n))
        hl = np.concatenate(lo_all) if lo_all else np.zeros(0)
        hu = np.concatenate(hi_all) if hi_all else np.zeros(0)
        # P, A and G are finite constants times finite powers of the span; what can carry a
        # NaN in from outside is the state (b), the reference (c) and the bounds (h_l, h_u)
        finite = (np.isfinite(cf).all() and np.isfinite(b).all()
                  and not np.isnan(hl).any() and not np.isnan(hu).any())
        if not finite:
            return QPSolution(None, "non-finite problem data", 0.0, soft)
        if (hl > hu).any():
            return QPSolution(None, "crossed bounds", 0.0, soft)
        solver = piqp.DenseSolver()
        solver.settings.eps_abs = self.eps
        solver.settings.eps_rel = self.eps
        solver.settings.max_iter = self.max_iter
        # τ-normalised rows are already well scaled: a light equilibration is enough (≈ 10% faster)
        solver.settings.preconditioner_iter = 2
        t = time.perf_counter()
        if n_slack:
            x_l = np.full(n, -np.inf)
            x_l[nx:] = 0.0
            solver.setup(np.asfortranarray(Pf), cf, np.asfortranarray(Af), b, np.asfortranarray(G_all),
                         h_l=hl, h_u=hu, x_l=x_l)
        else:
            solver.setup(np.asfortranarray(Pf), cf, np.asfortranarray(Af), b, np.asfortranarray(G_all),
                         h_l=hl, h_u=hu)
        status = solver.solve()
        qp_ms = (time.perf_counter() - t) * 1e3
        if status != piqp.PIQP_SOLVED:
            return QPSolution(None, getattr(status, "name", str(status)), qp_ms, soft)
        x = np.array(solver.result.x, dtype=float)
        xa = x[:nx]
        # Project onto the equalities: the start and landing states and the C² joins
        # are then met to round-off, not to the solver's tolerance.
        eq_res = 0.0
        if A.shape[0]:
            r = A @ xa - b
            if np.abs(r).max() > 1e-12:
                # minimum-norm correction; A has full row rank by construction
                xa = xa - A.T @ np.linalg.solve(A @ A.T, r)
            eq_res = float(np.abs(A @ xa - b).max())
        if not np.isfinite(xa).all():
            return QPSolution(None, "non-finite solution", qp_ms, soft)
        slack = float(x[nx:].max()) if n_slack else 0.0
        return QPSolution(xa, "solved", qp_ms, soft, slack, eq_res)
