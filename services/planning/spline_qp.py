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

Speed (the planner solves two to four of these every 10 ms): each piece writes its
rows straight into the problem arrays (``add_to`` / ``write``), the unit-span blocks
of a knot and sample pattern are cached (:class:`_Unit`), and a :class:`SolverPool`
keeps one piqp solver per problem shape.  The data handed to piqp are the same,
bit for bit, as stacking the pieces' ``terms`` / ``equality`` / ``inequality``
(tests/planning/test_spline_qp_fast.py).
"""
from __future__ import annotations

import math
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
_A_POW = np.array([0, 1, 2] * 4)       # derivative order of each row of _Unit.A_unit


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
        # the C² joins at T1 and T2 (eqs. 45–47): end rows of one segment minus start rows of the next
        self.joins = np.vstack([self.end[0, 1] - self.end[1, 0], self.end[1, 1] - self.end[2, 0]])
        # the 12 equality rows of one joint (eqs. 39–41, 42–44, 45–47) before their span powers _A_POW
        self.A_unit = np.vstack([self.end[0, 0], self.end[2, 1], self.joins])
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
            r.setflags(write=False)          # shared by every cycle with this pattern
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
        k = np.asarray(self.knots, float)
        self.knots = k
        kl = k.tolist() if k.shape == (4,) else None
        if kl is None or not all(math.isfinite(v) for v in kl) or not kl[0] < kl[1] < kl[2] < kl[3]:
            raise ValueError(f"JointVar {self.name}: need 4 increasing finite knots, got {self.knots}")
        self.dT = k[1:] - k[:-1]          # np.diff
        self.t0 = kl[0]
        self.span = kl[3] - kl[0]
        # rounding makes equal patterns (e.g. uniform knots) share one cache entry
        self.unit = _Unit.get(np.round((k - self.t0) / self.span, 12))
        self._cache: dict = {}
        self._u: dict = {}
        self._end_scale: np.ndarray | None = None
        self._join_scale: np.ndarray | None = None
        self._gl_times: np.ndarray | None = None

    @property
    def cols(self) -> slice:
        return slice(self.offset, self.offset + self.SIZE)

    def _place(self, block: np.ndarray, nx: int) -> np.ndarray:
        if nx == self.SIZE and self.offset == 0:
            return block
        out = np.zeros((block.shape[0], nx))
        out[:, self.cols] = block
        return out

    def unit_rows(self, t, deriv: int) -> np.ndarray:
        """Rows r (len(t), 18) with r·x[cols] = θ^(deriv)(t) (physical time); cached per ``t`` object."""
        key = (id(t), deriv)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is t:
            return hit[1]
        uh = self._u.get(id(t))
        if uh is not None and uh[0] is t:
            u = uh[1]
        else:
            u = np.round((np.asarray(t, float).reshape(-1) - self.t0) / self.span, 12)
            self._u[id(t)] = (t, u)
        r = self.unit.sample_rows(u, deriv)
        if deriv:
            r = r * self.span ** -deriv
        self._cache[key] = (t, r)
        return r

    def rows(self, t, deriv: int, nx: int) -> np.ndarray:
        """Rows r with r·x = θ^(deriv)(t) (physical-time derivative), (len(t), nx)."""
        key = (id(t), deriv, nx)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is t:
            return hit[1]
        out = self._place(self.unit_rows(t, deriv), nx)
        self._cache[key] = (t, out)
        return out

    def end_scale(self) -> np.ndarray:
        """(1, S⁻¹, S⁻²): the span powers of the θ, θ̇, θ̈ end rows."""
        if self._end_scale is None:
            self._end_scale = (self.span ** -np.arange(3.0))[:, None]
        return self._end_scale

    def join_scale(self) -> np.ndarray:
        """:meth:`end_scale` for the two C² joins, (6, 1)."""
        if self._join_scale is None:
            self._join_scale = np.vstack([self.end_scale(), self.end_scale()])
        return self._join_scale

    def end_rows(self, seg: int, end: int, nx: int) -> np.ndarray:
        """Rows for θ, θ̇, θ̈ at τ = end (0 or 1) of segment ``seg``, (3, nx)."""
        r = self.unit.end[seg, end] * self.end_scale()
        return self._place(r, nx)

    def gl_times(self) -> np.ndarray:
        """The 3 × 8 Gauss–Legendre nodes of the cost integrals, in swing time (flat, segment-major)."""
        if self._gl_times is None:
            self._gl_times = self.t0 + self.span * self.unit.gl_t
        return self._gl_times

    def spline_of(self, x: np.ndarray) -> PiecewiseQuintic:
        """:meth:`spline` of a solution already checked finite (a QPSolution's x), for 18 coefficients x."""
        return PiecewiseQuintic.trusted(self.knots.copy(), x.reshape(3, 6).copy(), self.dT.copy())

    def spline(self, x: np.ndarray) -> PiecewiseQuintic:
        c = np.asarray(x[self.cols], float).reshape(3, 6).copy()
        if not np.isfinite(c).all():
            return PiecewiseQuintic(self.knots.copy(), c)      # refuses it, with the usual message
        return PiecewiseQuintic.trusted(self.knots.copy(), c, self.dT.copy())


# ------------------------------------------------------------------ costs
# Each piece has the stacking form (``terms`` / ``equality`` / ``inequality``: full-width
# blocks) and the fast form SplineQP.solve uses (``add_to`` / ``write``: into the problem's
# arrays), which produce the same numbers.
@dataclass
class AngleCost:
    """weight · (1/D) ∫ (θ − θ_ref)² dt over the plan (eq. 34's H_θ); ``ref`` maps t → rad.

    ``ref_gl``: θ_ref already evaluated at ``var.gl_times()`` (then ``ref`` is not called)."""

    var: JointVar
    duration: float
    ref: Callable[[np.ndarray], np.ndarray] | None = None
    weight: float = 1.0
    ref_gl: np.ndarray | None = None

    def _scale(self) -> float:
        return 2 * self.weight * self.var.span / self.duration

    def _linear(self, s: float) -> np.ndarray | None:
        v = self.var
        if self.ref_gl is not None:
            r = np.asarray(self.ref_gl, float).reshape(3, -1)
        elif self.ref is not None:
            r = np.asarray(self.ref(v.gl_times()), float).reshape(3, -1)   # (3, 8)
        else:
            return None
        return (-s * ((r * v.unit.gl_w) @ _B0)).reshape(-1)

    def terms(self, nx: int) -> tuple[np.ndarray, np.ndarray]:
        v = self.var
        s = self._scale()
        P = np.zeros((nx, nx))
        P[v.cols, v.cols] = s * v.unit.K0
        c = np.zeros(nx)
        q = self._linear(s)
        if q is not None:
            c[v.cols] = q
        return P, c

    def add_to(self, P: np.ndarray, c: np.ndarray) -> None:
        v = self.var
        s = self._scale()
        P[v.cols, v.cols] += s * v.unit.K0
        q = self._linear(s)
        if q is not None:
            c[v.cols] += q


@dataclass
class JerkCost:
    """w · (1/D) ∫ (D³ d³θ/dt³)² dt (eq. 34's jerk term), dimensionless in D."""

    var: JointVar
    duration: float
    weight: float

    def _block(self) -> np.ndarray:
        v = self.var
        D = self.duration
        return (2 * self.weight * D ** 5 / v.span ** 5) * v.unit.K3

    def terms(self, nx: int) -> tuple[np.ndarray, np.ndarray]:
        v = self.var
        P = np.zeros((nx, nx))
        P[v.cols, v.cols] = self._block()
        return P, np.zeros(nx)

    def add_to(self, P: np.ndarray, c: np.ndarray) -> None:
        v = self.var
        P[v.cols, v.cols] += self._block()


# ------------------------------------------------------------------ equalities
@dataclass
class InitialState:
    """Eqs. 39–41: θ, θ̇, θ̈ at T0 equal the current state."""

    var: JointVar
    state: Sequence[float]

    n_rows = 3

    def equality(self, nx: int):
        return self.var.end_rows(0, 0, nx), np.asarray(self.state[:3], float)

    def write(self, A: np.ndarray, b: np.ndarray) -> None:
        v = self.var
        A[:, v.cols] = v.unit.end[0, 0] * v.end_scale()
        b[:] = self.state[:3]


@dataclass
class FinalState:
    """Eqs. 42–44: θ(T_F) = θ_F with zero velocity and acceleration."""

    var: JointVar
    theta: float

    n_rows = 3

    def equality(self, nx: int):
        return self.var.end_rows(2, 1, nx), np.array([self.theta, 0.0, 0.0])

    def write(self, A: np.ndarray, b: np.ndarray) -> None:
        v = self.var
        A[:, v.cols] = v.unit.end[2, 1] * v.end_scale()
        b[0] = self.theta
        b[1:] = 0.0


@dataclass
class Continuity:
    """Eqs. 45–47 and their counterparts at T2: C² joins of the three segments."""

    var: JointVar

    n_rows = 6

    def equality(self, nx: int):
        v = self.var
        rows = np.vstack([v.end_rows(0, 1, nx) - v.end_rows(1, 0, nx),
                          v.end_rows(1, 1, nx) - v.end_rows(2, 0, nx)])
        return rows, np.zeros(6)

    def write(self, A: np.ndarray, b: np.ndarray) -> None:
        # the two end-row blocks of each join sit in different segments' columns, so
        # (E_end − E_start)·scale is the difference of the scaled rows, bit for bit
        v = self.var
        A[:, v.cols] = v.unit.joins * v.join_scale()
        b[:] = 0.0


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

    def bounds(self):
        return np.asarray(self.lo, float), np.asarray(self.hi, float)

    def write(self, G: np.ndarray) -> None:
        v = self.var
        G[:, v.cols] = v.unit_rows(self.ts, 0)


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

    def bounds(self):
        n = np.size(self.ts)
        return np.full(n, -self.vmax), np.full(n, self.vmax)

    def write(self, G: np.ndarray) -> None:
        v = self.var
        G[:, v.cols] = v.unit_rows(self.ts, 1)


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

    def bounds(self):
        return np.asarray(self.rhs, float), np.full(len(self.rhs), np.inf)

    def write(self, G: np.ndarray) -> None:
        k, a = self.knee, self.ankle
        G[:, k.cols] = np.asarray(self.gk, float)[:, None] * k.unit_rows(self.ts, 0)
        G[:, a.cols] += np.asarray(self.ga, float)[:, None] * a.unit_rows(self.ts, 0)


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


class SolverPool:
    """Persistent piqp dense solvers, one per problem shape (n, equalities, inequalities, box bounds).

    A solver is set up afresh on every solve: ``setup`` on a reused solver gives piqp's answer
    bit for bit as on a new one, at half the set-up cost and with warm caches.  ``update`` is
    not used: piqp's dense ``update`` un-scales and re-scales the stored problem (including its
    box-bound scaling), which is not exact, and its solutions then differ from a fresh setup's
    by up to ~1e-6 on the soft problems (measured on the planner's QPs, issue 6).
    """

    def __init__(self, eps: float = 1e-8, max_iter: int = 60):
        self.eps = eps
        self.max_iter = max_iter
        self._solvers: dict = {}

    def get(self, key) -> "piqp.DenseSolver":
        s = self._solvers.get(key)
        if s is None:
            if len(self._solvers) > 64:
                self._solvers.clear()
            s = self._solvers[key] = _new_solver(self.eps, self.max_iter)
        return s


def _new_solver(eps: float, max_iter: int) -> "piqp.DenseSolver":
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = eps
    solver.settings.eps_rel = eps
    solver.settings.max_iter = max_iter
    # τ-normalised rows are already well scaled: a light equilibration is enough (≈ 10% faster)
    solver.settings.preconditioner_iter = 2
    return solver


class SplineQP:
    """Stack costs and constraints into one dense QP and solve it with piqp.

    ``pool``: a :class:`SolverPool` to reuse solvers across solves (the planner keeps one);
    without it every solve sets up a new solver.
    """

    def __init__(self, nx: int, costs: Sequence, equalities: Sequence, inequalities: Sequence,
                 eps: float = 1e-8, max_iter: int = 60, pool: SolverPool | None = None):
        self.nx = nx
        self.costs = list(costs)
        self.equalities = list(equalities)
        self.inequalities = list(inequalities)
        self.eps = eps
        self.max_iter = max_iter
        self.pool = pool

    def matrices(self):
        """The stacked problem (P, c, A, b, [((G, lo, hi), piece)]) from the pieces' full-width blocks."""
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

    def problem(self, soft: bool = False):
        """The arrays handed to piqp: (P, c, A, b, G, h_l, h_u, x_l or None, A for the projection).

        Hard inequality rows first, in order; then each soft one as lo − s ≤ G x (and, where
        hi is finite, G x − s ≤ hi) with its own slacks s ≥ 0, penalised in P and c.
        P, A and G are Fortran-ordered (piqp's layout); the projection's A is C-ordered.
        """
        nx = self.nx
        ineq = []
        n_slack = 0
        m = 0
        for g in self.inequalities:
            lo, hi = g.bounds() if hasattr(g, "bounds") else g.inequality(nx)[1:]
            is_soft = soft and g.soft
            k = len(lo)
            has_hi = np.isfinite(hi) if is_soft else None
            n_hi = int(has_hi.sum()) if is_soft else 0
            ineq.append((g, is_soft, lo, hi, k, has_hi, n_hi))
            if is_soft:
                n_slack += k
            m += k + n_hi
        n = nx + n_slack
        P = np.zeros((n, n), order="F")
        c = np.zeros(n)
        Pv, cv = P[:nx, :nx], c[:nx]
        for term in self.costs:
            if hasattr(term, "add_to"):
                term.add_to(Pv, cv)
            else:
                p, q = term.terms(nx)
                Pv += p
                cv += q
        p_eq = sum(e.n_rows if hasattr(e, "write") else e.equality(nx)[0].shape[0] for e in self.equalities)
        A = np.zeros((p_eq, nx))
        b = np.zeros(p_eq)
        r = 0
        for e in self.equalities:
            if hasattr(e, "write"):
                k = e.n_rows
                e.write(A[r:r + k], b[r:r + k])
            else:
                a_, b_ = e.equality(nx)
                k = a_.shape[0]
                A[r:r + k] = a_
                b[r:r + k] = b_
            r += k
        G = np.zeros((m, n), order="F")
        hl = np.empty(m)
        hu = np.empty(m)
        r = 0
        for g, is_soft, lo, hi, k, _, _ in ineq:
            if is_soft:
                continue
            _write_rows(g, G[r:r + k, :nx], nx)
            hl[r:r + k] = lo
            hu[r:r + k] = hi
            r += k
        si = nx
        for g, is_soft, lo, hi, k, has_hi, n_hi in ineq:
            if not is_soft:
                continue
            # θ + s ≥ lo and θ − s ≤ hi: one slack relaxes whichever side is violated
            _write_rows(g, G[r:r + k, :nx], nx)
            idx = np.arange(k)
            G[r + idx, si + idx] = 1.0
            hl[r:r + k] = lo
            hu[r:r + k] = np.inf
            if n_hi:
                G[r + k:r + k + n_hi, :nx] = G[r:r + k, :nx][has_hi]
                G[r + k + np.arange(n_hi), si + idx[has_hi]] = -1.0
                hl[r + k:r + k + n_hi] = -np.inf
                hu[r + k:r + k + n_hi] = hi[has_hi]
            sl = np.arange(si, si + k)
            P[sl, sl] = 2 * g.penalty
            c[si:si + k] = g.penalty_l1
            r += k + n_hi
            si += k
        if n_slack:
            Af = np.zeros((p_eq, n), order="F")
            Af[:, :nx] = A
            x_l = np.full(n, -np.inf)
            x_l[nx:] = 0.0
        else:
            Af = np.asfortranarray(A)
            x_l = None
        return P, c, Af, b, G, hl, hu, x_l, A

    def solve(self, soft: bool = False) -> QPSolution:
        """Solve; with ``soft`` the soft inequalities get penalised slacks."""
        P, c, Af, b, G, hl, hu, x_l, A = self.problem(soft)
        if self.pool is not None and self.pool.eps == self.eps and self.pool.max_iter == self.max_iter:
            solver = self.pool.get((P.shape[0], A.shape[0], G.shape[0], x_l is not None))
        else:
            solver = _new_solver(self.eps, self.max_iter)
        return _run(solver, self.nx, P, c, Af, b, G, hl, hu, x_l, A, None, soft)


def _run(solver, nx: int, P, c, Af, b, G, hl, hu, x_l, A, AAT, soft: bool) -> QPSolution:
    """Check the data, solve with ``solver`` (set up afresh), project onto the equalities."""
    # P, A and G are finite constants times finite powers of the span; what can carry a
    # NaN in from outside is the state (b), the reference (c) and the bounds (h_l, h_u).
    # hl <= hu everywhere rules out both NaN bounds and crossed ones in one pass.
    if not ((hl <= hu).all() and np.isfinite(c).all() and np.isfinite(b).all()):
        if not (np.isfinite(c).all() and np.isfinite(b).all() and not np.isnan(hl).any()
                and not np.isnan(hu).any()):
            return QPSolution(None, "non-finite problem data", 0.0, soft)
        return QPSolution(None, "crossed bounds", 0.0, soft)
    t = time.perf_counter()
    if x_l is not None:
        solver.setup(P, c, Af, b, G, h_l=hl, h_u=hu, x_l=x_l)
    else:
        solver.setup(P, c, Af, b, G, h_l=hl, h_u=hu)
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
            xa = xa - A.T @ np.linalg.solve(A @ A.T if AAT is None else AAT, r)
            r = A @ xa - b
        eq_res = float(np.abs(r).max())
    if not np.isfinite(xa).all():
        return QPSolution(None, "non-finite solution", qp_ms, soft)
    slack = float(x[nx:].max()) if P.shape[0] > nx else 0.0
    return QPSolution(xa, "solved", qp_ms, soft, slack, eq_res)


def _write_rows(g, out: np.ndarray, nx: int) -> None:
    if hasattr(g, "write"):
        g.write(out)
    else:
        out[:] = g.inequality(nx)[0]


# ------------------------------------------------------------------ the planner's cycle
class CycleQP:
    """The planner's spline QPs of one cycle: one knot vector, one set of sample times (eqs. 34–47).

    What does not change between the QPs of a cycle — the Hessian of eq. 34 (angle and jerk
    terms), the equality rows of eqs. 39–47 with the projection's A Aᵀ, the angle and velocity
    rows at the samples — is built once and shared by both joints (alternating) or all SQP
    iterates (joint, :class:`PairQP`); a solve writes only its own vectors.  The data are those
    :meth:`SplineQP.problem` builds from the pieces (AngleCost, JerkCost, InitialState,
    FinalState, Continuity, AngleBounds, VelocityLimits, LinearClearance), bit for bit
    (tests/planning/test_spline_qp_fast.py); solves go through ``pool``.
    """

    def __init__(self, var: JointVar, ts: np.ndarray, duration: float, jerk_weight: float,
                 pool: SolverPool):
        self.var = var
        self.ts = ts
        self.pool = pool
        self.n = n = ts.size
        u = var.unit
        self.s0 = 2 * 1.0 * var.span / duration           # AngleCost's scale (weight 1)
        P1 = np.zeros((18, 18), order="F")
        P1 += self.s0 * u.K0
        P1 += (2 * jerk_weight * duration ** 5 / var.span ** 5) * u.K3
        self.P1 = P1
        # eqs. 39–41, 42–44, 45–47: each row times the span power of its derivative order
        A1 = u.A_unit * var.end_scale()[_A_POW]
        self.A1 = A1
        self.A1f = np.asfortranarray(A1)
        self.AAT1 = A1 @ A1.T
        self.R0 = var.unit_rows(ts, 0)
        self.R1 = var.unit_rows(ts, 1)
        G = np.zeros((2 * n, 18), order="F")
        G[:n] = self.R0
        G[n:] = self.R1
        self.G1 = G
        self._soft: dict = {}

    def linear(self, ref_gl: np.ndarray | None) -> np.ndarray:
        """The linear term of eq. 34's angle cost for θ_ref given at ``var.gl_times()`` (zeros if None)."""
        c = np.zeros(18)
        if ref_gl is not None:
            c += (-self.s0 * ((np.asarray(ref_gl, float).reshape(3, -1) * self.var.unit.gl_w) @ _B0)).reshape(-1)
        return c

    @staticmethod
    def _b1(state, final) -> np.ndarray:
        b = np.zeros(12)
        b[:3] = state[:3]
        b[3] = final
        return b

    # -------------------------------------------------- one joint (alternating)
    def joint_problem(self, c, state, final, lo, hi, vmax):
        """Hard: min eq. 34 s.t. eqs. 39–47, lo ≤ θ(t_k) ≤ hi, |θ̇(t_k)| ≤ vmax."""
        n = self.n
        hl = np.empty(2 * n)
        hu = np.empty(2 * n)
        hl[:n] = lo
        hu[:n] = hi
        hl[n:] = -vmax
        hu[n:] = vmax
        return self.P1, c, self.A1f, self._b1(state, final), self.G1, hl, hu, None, self.A1

    def joint_soft_problem(self, c, state, final, lo, hi, lim_lo, lim_hi, vmax,
                           penalty: float = AngleBounds.penalty, penalty_l1: float = AngleBounds.penalty_l1):
        """Soft: the bounds lo/hi relaxed by penalised slacks, the joint and velocity limits hard."""
        n = self.n
        hi = np.asarray(hi, float)
        has_hi = np.isfinite(hi)
        key = has_hi.tobytes()
        hit = self._soft.get(key)
        if hit is None:
            n_hi = int(has_hi.sum())
            m = 3 * n + n_hi
            N = 18 + n
            G = np.zeros((m, N), order="F")
            G[:n, :18] = self.R0
            G[n:2 * n, :18] = self.R1
            idx = np.arange(n)
            G[2 * n:3 * n, :18] = self.R0
            G[2 * n + idx, 18 + idx] = 1.0
            G[3 * n:, :18] = self.R0[has_hi]
            G[3 * n + np.arange(n_hi), 18 + idx[has_hi]] = -1.0
            P = np.zeros((N, N), order="F")
            P[:18, :18] = self.P1
            P[18 + idx, 18 + idx] = 2 * penalty
            Af = np.zeros((12, N), order="F")
            Af[:, :18] = self.A1
            x_l = np.full(N, -np.inf)
            x_l[18:] = 0.0
            hit = self._soft[key] = (G, P, Af, x_l, n_hi)
        G, P, Af, x_l, n_hi = hit
        cf = np.empty(18 + n)
        cf[:18] = c
        cf[18:] = penalty_l1
        m = G.shape[0]
        hl = np.empty(m)
        hu = np.empty(m)
        hl[:n] = lim_lo
        hu[:n] = lim_hi
        hl[n:2 * n] = -vmax
        hu[n:2 * n] = vmax
        hl[2 * n:3 * n] = lo
        hu[2 * n:3 * n] = np.inf
        hl[3 * n:] = -np.inf
        hu[3 * n:] = hi[has_hi]
        return P, cf, Af, self._b1(state, final), G, hl, hu, x_l, self.A1

    def solve_joint(self, c, state, final, lo, hi, vmax) -> QPSolution:
        return self._solve(self.joint_problem(c, state, final, lo, hi, vmax), 18, False, self.AAT1)

    def solve_joint_soft(self, c, state, final, lo, hi, lim_lo, lim_hi, vmax) -> QPSolution:
        return self._solve(self.joint_soft_problem(c, state, final, lo, hi, lim_lo, lim_hi, vmax), 18, True,
                           self.AAT1)

    def _solve(self, prob, nx: int, soft: bool, AAT) -> QPSolution:
        P, c, Af, b, G, hl, hu, x_l, A = prob
        solver = self.pool.get((P.shape[0], A.shape[0], G.shape[0], x_l is not None))
        return _run(solver, nx, P, c, Af, b, G, hl, hu, x_l, A, AAT, soft)

    def pair(self, hf_ts: np.ndarray | None, ground_ts: np.ndarray | None) -> "PairQP":
        return PairQP(self, hf_ts, ground_ts)


class PairQP:
    """Both joints in one 36-variable QP (the joint planner's SQP step), on a :class:`CycleQP`'s blocks.

    Row order as the planner stacks its pieces: velocity limits (knee, ankle), the heel-first
    rows (θa − θk ≥ φ_min − θh at ``hf_ts``), the trust-region angle bounds (knee, ankle),
    then toe and heel clearance linearised at ``ground_ts``.  The soft problem puts the
    heel-first and clearance rows (LinearClearance's penalties) on slacks.
    """

    def __init__(self, cq: CycleQP, hf_ts: np.ndarray | None, ground_ts: np.ndarray | None):
        self.cq = cq
        n = cq.n
        var = cq.var
        self.n_hf = n_hf = 0 if hf_ts is None else hf_ts.size
        self.n_g = n_g = 0 if ground_ts is None else ground_ts.size
        P = np.zeros((36, 36), order="F")
        P[:18, :18] = cq.P1
        P[18:, 18:] = cq.P1
        self.P = P
        A = np.zeros((24, 36))
        A[:12, :18] = cq.A1
        A[12:, 18:] = cq.A1
        self.A = A
        self.Af = np.asfortranarray(A)
        self.AAT = A @ A.T
        # constant row blocks (36 columns)
        HF = np.zeros((n_hf, 36))
        if n_hf:
            one = np.ones(n_hf)
            r = var.unit_rows(hf_ts, 0)
            HF[:, :18] = (-one)[:, None] * r
            HF[:, 18:] += one[:, None] * r
        self.HF = HF
        self.Rg = var.unit_rows(ground_ts, 0) if n_g else np.zeros((0, 18))
        # hard G: vel_k, vel_a, hf, trust_k, trust_a, toe, heel
        self.m = m = 4 * n + n_hf + 2 * n_g
        G = np.zeros((m, 36), order="F")
        G[0:n, :18] = cq.R1
        G[n:2 * n, 18:] = cq.R1
        G[2 * n:2 * n + n_hf] = HF
        o = 2 * n + n_hf
        G[o:o + n, :18] = cq.R0
        G[o + n:o + 2 * n, 18:] = cq.R0
        self.G = G
        self._soft = None

    def _lin_rows(self, G, r0: int, lin) -> None:
        """Toe and heel rows [gk·R | ga·R] from ``r0`` on (LinearClearance.write)."""
        n_g = self.n_g
        for j, (gk, _ga, _) in enumerate(lin):
            rows = slice(r0 + j * n_g, r0 + (j + 1) * n_g)
            G[rows, :18] = np.asarray(gk, float)[:, None] * self.Rg
            G[rows, 18:36] = 0.0
            G[rows, 18:36] += np.asarray(lin[j][1], float)[:, None] * self.Rg

    def problem(self, ck, ca, ks, kF, as_, aF, vk: float, va: float, hf_rhs, trust, lin, soft: bool):
        """The arrays for piqp.  ``trust`` = (knee lo, knee hi, ankle lo, ankle hi); ``lin`` = [(gk, ga, rhs)]
        for toe and heel (empty without ground samples)."""
        cq = self.cq
        n, n_hf, n_g = cq.n, self.n_hf, self.n_g
        if n_g and len(lin) != 2:
            raise ValueError("PairQP: toe and heel rows expected")
        b = np.empty(24)
        b[:12] = cq._b1(ks, kF)
        b[12:] = cq._b1(as_, aF)
        if not soft:
            c = np.zeros(36)
            c[:18] += ck
            c[18:] += ca
            G = self.G
            o = 4 * n + n_hf
            if n_g:
                self._lin_rows(G, o, lin)
            hl = np.empty(self.m)
            hu = np.empty(self.m)
            hl[0:n] = -vk
            hu[0:n] = vk
            hl[n:2 * n] = -va
            hu[n:2 * n] = va
            hl[2 * n:2 * n + n_hf] = hf_rhs if n_hf else 0.0
            hu[2 * n:2 * n + n_hf] = np.inf
            t = 2 * n + n_hf
            hl[t:t + n], hu[t:t + n], hl[t + n:t + 2 * n], hu[t + n:t + 2 * n] = trust
            for j in range(2 if n_g else 0):
                hl[o + j * n_g:o + (j + 1) * n_g] = lin[j][2]
                hu[o + j * n_g:o + (j + 1) * n_g] = np.inf
            return self.P, c, self.Af, b, G, hl, hu, None, self.A
        # soft: hard rows vel_k, vel_a, trust_k, trust_a; then [hf | E], [toe | E], [heel | E]
        ns = n_hf + 2 * n_g
        N = 36 + ns
        if self._soft is None:
            m = 4 * n + ns
            G = np.zeros((m, N), order="F")
            G[0:n, :18] = cq.R1
            G[n:2 * n, 18:36] = cq.R1
            G[2 * n:3 * n, :18] = cq.R0
            G[3 * n:4 * n, 18:36] = cq.R0
            G[4 * n:4 * n + n_hf, :36] = self.HF
            k = np.arange(ns)
            G[4 * n + k, 36 + k] = 1.0
            P = np.zeros((N, N), order="F")
            P[:36, :36] = self.P
            P[36 + k, 36 + k] = 2 * LinearClearance.penalty
            Af = np.zeros((24, N), order="F")
            Af[:, :36] = self.A
            x_l = np.full(N, -np.inf)
            x_l[36:] = 0.0
            self._soft = (G, P, Af, x_l)
        G, P, Af, x_l = self._soft
        if n_g:
            self._lin_rows(G, 4 * n + n_hf, lin)
        c = np.zeros(N)
        c[:18] += ck
        c[18:36] += ca
        c[36:] = LinearClearance.penalty_l1
        m = G.shape[0]
        hl = np.empty(m)
        hu = np.empty(m)
        hl[0:n] = -vk
        hu[0:n] = vk
        hl[n:2 * n] = -va
        hu[n:2 * n] = va
        hl[2 * n:3 * n], hu[2 * n:3 * n], hl[3 * n:4 * n], hu[3 * n:4 * n] = trust
        o = 4 * n
        if n_hf:
            hl[o:o + n_hf] = hf_rhs
        o += n_hf
        for j in range(2 if n_g else 0):
            hl[o + j * n_g:o + (j + 1) * n_g] = lin[j][2]
        hu[4 * n:] = np.inf
        return P, c, Af, b, G, hl, hu, x_l, self.A

    def solve(self, *args, soft: bool = False) -> QPSolution:
        prob = self.problem(*args, soft=soft)
        P, c, Af, b, G, hl, hu, x_l, A = prob
        solver = self.cq.pool.get((P.shape[0], A.shape[0], G.shape[0], x_l is not None))
        return _run(solver, 36, P, c, Af, b, G, hl, hu, x_l, A, self.AAT, soft)
