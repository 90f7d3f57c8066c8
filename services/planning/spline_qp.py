"""The spline QP of paper eqs. 30–47, as pieces that each contribute rows, stacked by :func:`stack`.

Each joint is three quintic segments (eqs. 30–33), each in its own normalised time
τ = (t − T_i)/ΔT_i, so the 18 coefficients of a joint are all of order "one angle" and the QP
stays well conditioned (NOTES.md).  One :class:`SplineBasis` holds what a cycle's QPs share:
the knot vector, the sample times, and the rows and Gram matrices on them.  In the style of mink's
limits, every piece has one method returning its rows:

* the cost (eq. 34), :class:`SplineCost`: ∫ (θ − θ_ref)² dt (θ_ref = 0 in the paper, or the
  minimum-jerk plan) plus w ∫ θ'''² dt, both made dimensionless with the swing duration D;
* the equalities, :class:`BoundaryConditions`: the start state (eqs. 39–41), the landing state
  (eqs. 42–44) and C² joins at the interior knots (eqs. 45–47);
* the inequalities, each ``rows(basis) -> Constraint(G, lo, hi)`` at the sample times:
  :class:`AngleBounds` (eqs. 35–36; also the joint planner's trust region),
  :class:`VelocityLimits` (eqs. 37–38), :class:`HeelFirst` (foot pitch, exact and linear) and
  :class:`LinearClearance` (toe / heel height linearised about a plan, the joint planner).

**Soft rows, as an exact penalty.**  A constraint marked ``soft`` gets one slack s ≥ 0 per row
(lo − s ≤ G x ≤ hi + s), with cost ``penalty`` s² + ``penalty_l1`` s.  The L1 term makes it an
exact penalty: at s = 0 the quadratic has no slope, so when the hard problem is feasible and
``penalty_l1`` exceeds its multipliers, the soft problem's solution *is* the hard one (s = 0).  So
the soft problem alone can stand in for "the hard one, else the soft one" in one solve, and its
slacks say which case it was (:data:`SLACK_TOL`).  It is the larger QP (one slack per soft row), so
the planner uses it alone only where the hard problem is likely infeasible
(:meth:`~services.planning.planner.SwingPlanner._solve`).

:func:`solve` hands the stacked :class:`~services.common.qp.Problem` to a
:class:`~services.common.qp.SolverPool` and projects the solution onto the equalities, so the
start and landing states and the joins hold to round-off.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from services.common.qp import Problem, Solution, SolverPool, project_onto_equalities
from services.planning.spline import PiecewiseQuintic, basis

# A slack above this (rad or m) means the hard problem had no solution (see the module docstring).
SLACK_TOL = 1e-6

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_TAU = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W
_B0 = basis(_GL_TAU, 0)   # (8, 6)
_B3 = basis(_GL_TAU, 3)
_GRAM0 = (_B0.T * _GL_W) @ _B0          # integral over [0, 1] of b bᵀ
_GRAM3 = (_B3.T * _GL_W) @ _B3          # the same for the third derivative
_END = {0: np.stack([basis(0.0, d) for d in range(3)]), 1: np.stack([basis(1.0, d) for d in range(3)])}
_POW = np.arange(6)
_A_POW = np.array([0, 1, 2] * 4)       # derivative order of each of a joint's 12 equality rows

NX = 18                                 # coefficients of one joint
# piqp gets the equalities with unit-norm rows (SplineBasis.As; issue 23).  False: the raw rows, as before
# (kept for bench_planning's before/after figures)
EQUALITY_ROW_SCALING = True
_CONSTANTS: dict = {}                   # read-only per-sample bounds, by (samples, value)


class _Unit:
    """The matrices of one knot pattern on a unit span, cached by the pattern's values.

    With the knots and samples at fixed fractions of the remaining swing (the planner's case)
    every row and Gram matrix is a constant times a power of the span S, so a cycle only
    rescales these."""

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
        end = np.zeros((3, 2, 3, NX))
        for seg in range(3):
            for e in (0, 1):
                end[seg, e, :, 6 * seg:6 * seg + 6] = _END[e] / self.dT[seg] ** np.arange(3)[:, None]
        joins = np.vstack([end[0, 1] - end[1, 0], end[1, 1] - end[2, 0]])
        # the 12 equality rows of one joint (eqs. 39–41, 42–44, 45–47), before their span powers _A_POW
        self.A_unit = np.vstack([end[0, 0], end[2, 1], joins])
        # Each equality row divided by its norm (issue 23): the raw rows are θ, θ̇ and θ̈ at a knot, whose norms
        # grow as ΔT⁻ᵈ (up to ~10⁴ late in a swing, with right-hand sides of ~10² rad/s²); piqp's two Ruiz
        # passes do not even them out and its interior-point iterations tripled on those QPs.  Scaling a row
        # and its right-hand side together leaves the feasible set, and so the solution, unchanged.
        self.A_unit_n = self.A_unit / np.linalg.norm(self.A_unit, axis=1)[:, None]
        self.AAT_unit_n = self.A_unit_n @ self.A_unit_n.T
        self.rows: dict = {}

    def sample_rows(self, u: np.ndarray, deriv: int) -> np.ndarray:
        """Rows r (len(u), 18), r·x = d^deriv θ/du^deriv at the unit-span times u; cached by u's values."""
        key = (u.tobytes(), deriv)
        r = self.rows.get(key)
        if r is None:
            if len(self.rows) > 256:
                self.rows.clear()
            seg = np.minimum(np.maximum(np.searchsorted(self.knots, u, side="right") - 1, 0), 2)
            tau = (u - self.knots[seg]) / self.dT[seg]
            B = basis(tau, deriv) / self.dT[seg][:, None] ** deriv
            r = np.zeros((u.size, NX))
            r[np.arange(u.size)[:, None], 6 * seg[:, None] + _POW] = B
            r.setflags(write=False)          # shared by every cycle with this pattern
            self.rows[key] = r
        return r


def check_knots(knots) -> np.ndarray:
    k = np.asarray(knots, float)
    kl = k.tolist() if k.shape == (4,) else None
    if kl is None or not all(math.isfinite(v) for v in kl) or not kl[0] < kl[1] < kl[2] < kl[3]:
        raise ValueError(f"spline QP: need 4 increasing finite knots, got {knots}")
    return k


class SplineBasis:
    """What every QP of one cycle shares: knots (4), sample times, and ``joints`` joints' 18
    coefficients each, one after the other in x (``joints = 2``: knee then ankle, the joint planner).

    Built once per cycle: ``R0`` / ``R1`` (θ and θ̇ rows at the samples, (n, 18)), the cost's
    Hessian ``P`` (eq. 34), the equality rows ``A`` (eqs. 39–47) with ``A Aᵀ`` for the projection,
    and the cost's Gauss–Legendre nodes ``gl_times`` (flat, segment-major).
    """

    def __init__(self, knots, ts: np.ndarray, duration: float, jerk_weight: float, joints: int = 1):
        k = check_knots(knots)
        self.knots = k
        self.dT = k[1:] - k[:-1]
        self.t0 = float(k[0])
        self.span = float(k[3] - k[0])
        self.duration = float(duration)
        self.joints = joints
        self.nx = NX * joints
        self.ts = ts
        self.n = ts.size
        # rounding makes equal patterns (e.g. uniform knots) share one cache entry
        self.unit = u = _Unit.get(np.round((k - self.t0) / self.span, 12))
        us = np.round((np.asarray(ts, float).reshape(-1) - self.t0) / self.span, 12)
        self.R0 = u.sample_rows(us, 0)
        self.R1 = u.sample_rows(us, 1) * self.span ** -1
        self.gl_times = self.t0 + self.span * u.gl_t
        # eq. 34: (2/D) ∫ (θ − θ_ref)² dt + w (2/D) ∫ (D³ θ''')² dt, on the unit span
        self.angle_scale = 2.0 * self.span / self.duration
        P1 = np.zeros((NX, NX), order="F")
        P1 += self.angle_scale * u.K0
        P1 += (2 * jerk_weight * self.duration ** 5 / self.span ** 5) * u.K3
        A1 = u.A_unit * (self.span ** -np.arange(3.0))[_A_POW][:, None]
        if joints == 1:
            self.P, self.A = P1, A1
        else:
            self.P = np.zeros((self.nx, self.nx), order="F")
            self.A = np.zeros((12 * joints, self.nx))
            for j in range(joints):
                c = self.cols(j)
                self.P[c, c] = P1
                self.A[12 * j:12 * j + 12, c] = A1
        self.AAT = self.A @ self.A.T
        self.Af = np.asfortranarray(self.A)
        # the equalities as handed to piqp, each row of unit norm: As = diag(eq_scale) A (see _Unit)
        es = (self.span ** np.arange(3.0))[_A_POW] / np.linalg.norm(u.A_unit, axis=1)
        if joints == 1:
            self.eq_scale = es
            self.As, self.AsAT = u.A_unit_n, u.AAT_unit_n
        else:
            self.eq_scale = np.tile(es, joints)
            self.As = np.zeros((12 * joints, self.nx))
            for j in range(joints):
                self.As[12 * j:12 * j + 12, self.cols(j)] = u.A_unit_n
            self.AsAT = self.As @ self.As.T
        self.Asf = np.asfortranarray(self.As)

    def constant(self, v: float) -> np.ndarray:
        """A read-only bound ``v`` at every sample (the joint and velocity limits recur in every cycle)."""
        key = (self.n, v)
        a = _CONSTANTS.get(key)
        if a is None:
            if len(_CONSTANTS) > 256:
                _CONSTANTS.clear()
            a = _CONSTANTS[key] = np.full(self.n, v)
            a.setflags(write=False)
        return a

    def cols(self, joint: int) -> slice:
        return slice(NX * joint, NX * joint + NX)

    def rows(self, joint: int, R: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
        """``R`` (k, 18), times ``scale`` per row, in ``joint``'s columns of a full-width (k, nx) block."""
        if scale is not None:
            R = scale[:, None] * R
        if self.joints == 1:
            return R
        out = np.zeros((R.shape[0], self.nx))
        out[:, self.cols(joint)] = R
        return out

    def spline(self, x: np.ndarray, joint: int = 0) -> PiecewiseQuintic:
        """One joint's trajectory from a solution (checked finite by :func:`solve`)."""
        c = x[self.cols(joint)].reshape(3, 6).copy()
        return PiecewiseQuintic.trusted(self.knots.copy(), c, self.dT.copy())


@dataclass
class Constraint:
    """Rows lo ≤ G x ≤ hi; ``soft`` rows get a slack with cost penalty·s² + penalty_l1·s."""

    G: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    soft: bool = False
    penalty: float = 0.0
    penalty_l1: float = 0.0


# Slack prices: angles per rad (² for the quadratic term), heights per m.
ANGLE_PENALTY, ANGLE_PENALTY_L1 = 1e4, 1e2
HEIGHT_PENALTY, HEIGHT_PENALTY_L1 = 1e6, 1e3


# ------------------------------------------------------------------ cost and equalities
@dataclass
class SplineCost:
    """Eq. 34 for every joint: (2/D) ∫ (θ − θ_ref)² dt + jerk; ``refs_gl[j]``: θ_ref of joint j at
    ``basis.gl_times`` (None: θ_ref = 0, the paper)."""

    refs_gl: Sequence[np.ndarray | None]

    def terms(self, b: SplineBasis) -> tuple[np.ndarray, np.ndarray]:
        parts = [np.zeros(NX) if ref is None else
                 (-b.angle_scale * ((np.asarray(ref, float).reshape(3, -1) * b.unit.gl_w) @ _B0)).reshape(-1)
                 for ref in self.refs_gl]
        return b.P, parts[0] if len(parts) == 1 else np.concatenate(parts)


@dataclass
class BoundaryConditions:
    """Eqs. 39–47 for every joint: θ, θ̇, θ̈ at T0 equal ``states[j]``, θ(T_F) = ``finals[j]`` with zero
    velocity and acceleration, and C² joins at the two interior knots."""

    states: Sequence[Sequence[float]]
    finals: Sequence[float]

    def terms(self, b: SplineBasis) -> tuple[np.ndarray, np.ndarray]:
        rhs = []
        for s, f in zip(self.states, self.finals):
            rhs += [s[0], s[1], s[2], f] + [0.0] * 8      # start θ, θ̇, θ̈; landing θ; zeros for the rest
        return b.A, np.array(rhs)


# ------------------------------------------------------------------ inequalities
@dataclass
class AngleBounds:
    """Eqs. 35–36: lo(t_k) ≤ θ(t_k) ≤ hi(t_k) at the samples (arrays or scalars)."""

    joint: int
    lo: np.ndarray | float
    hi: np.ndarray | float
    soft: bool = False

    def rows(self, b: SplineBasis) -> Constraint:
        return Constraint(b.rows(self.joint, b.R0), _per_sample(self.lo, b), _per_sample(self.hi, b),
                          self.soft, ANGLE_PENALTY, ANGLE_PENALTY_L1)


def _per_sample(v, b: SplineBasis) -> np.ndarray:
    """A bound per sample from an array or a scalar."""
    if isinstance(v, np.ndarray) and v.shape == (b.n,):
        return v
    return b.constant(float(v)) if np.ndim(v) == 0 else np.asarray(v, float).reshape(b.n)


@dataclass
class VelocityLimits:
    """Eqs. 37–38: |θ̇(t_k)| ≤ vmax at the samples."""

    joint: int
    vmax: float

    def rows(self, b: SplineBasis) -> Constraint:
        v = float(self.vmax)
        return Constraint(b.rows(self.joint, b.R1), b.constant(-v), b.constant(v))


@dataclass
class HeelFirst:
    """Foot pitch θh − θk + θa ≥ φ_min at the samples ``mask``: −θk + θa ≥ ``rhs`` = φ_min − θh (exact, linear;
    joint planner, knee = joint 0, ankle = joint 1)."""

    mask: np.ndarray
    rhs: np.ndarray
    soft: bool = True

    def rows(self, b: SplineBasis) -> Constraint:
        R = b.R0[self.mask]
        G = np.zeros((R.shape[0], b.nx))
        G[:, b.cols(0)] = -R
        G[:, b.cols(1)] = R
        rhs = np.asarray(self.rhs, float)
        return Constraint(G, rhs, np.full(rhs.size, np.inf), self.soft, HEIGHT_PENALTY, HEIGHT_PENALTY_L1)


@dataclass
class LinearClearance:
    """Toe or heel height, linearised about a plan, ≥ a margin at the samples ``mask`` (joint planner).

    z(θk, θa) ≈ z* + gk (θk − θk*) + ga (θa − θa*) ≥ m  ⇔  gk θk + ga θa ≥ ``rhs`` = m − z* + gk θk* + ga θa*.
    """

    mask: np.ndarray
    gk: np.ndarray
    ga: np.ndarray
    rhs: np.ndarray
    soft: bool = True

    def rows(self, b: SplineBasis) -> Constraint:
        R = b.R0[self.mask]
        G = np.zeros((R.shape[0], b.nx))
        G[:, b.cols(0)] = np.asarray(self.gk, float)[:, None] * R
        G[:, b.cols(1)] = np.asarray(self.ga, float)[:, None] * R
        rhs = np.asarray(self.rhs, float)
        return Constraint(G, rhs, np.full(rhs.size, np.inf), self.soft, HEIGHT_PENALTY, HEIGHT_PENALTY_L1)


# ------------------------------------------------------------------ stacking and solving
class _SoftLayout:
    """The parts of a soft problem that depend only on its shape (cached, shared by every cycle): the slack
    columns' ±1 entries of G, their penalties in P and c, the box x_l ≥ 0 and the fixed infinite bounds."""

    _cache: dict = {}

    @classmethod
    def get(cls, nx: int, m_hard: int, relaxed, upper) -> "_SoftLayout":
        key = (nx, m_hard, tuple((r.lo.size, r.penalty, r.penalty_l1, u.tobytes()) for r, u in zip(relaxed, upper)))
        lay = cls._cache.get(key)
        if lay is None:
            if len(cls._cache) > 256:
                cls._cache.clear()
            lay = cls._cache[key] = cls(nx, m_hard, relaxed, upper)
        return lay

    def __init__(self, nx: int, m_hard: int, relaxed, upper):
        n_slack = sum(r.lo.size for r in relaxed)
        m = m_hard + n_slack + sum(int(u.sum()) for u in upper)
        N = nx + n_slack
        G = np.zeros((m, N), order="F")
        P = np.zeros((N, N), order="F")
        c = np.zeros(N)
        hl = np.full(m, -np.inf)
        hu = np.full(m, np.inf)
        self.parts = []             # per relaxed constraint: (rows lo − s ≤ G x, rows G x − s ≤ hi, upper mask)
        k0, s = m_hard, nx
        for r, up in zip(relaxed, upper):
            k = r.lo.size
            idx = np.arange(k)
            G[k0 + idx, s + idx] = 1.0
            n_up = int(up.sum())
            G[k0 + k + np.arange(n_up), s + idx[up]] = -1.0
            P[s + idx, s + idx] = 2 * r.penalty
            c[s:s + k] = r.penalty_l1
            self.parts.append((slice(k0, k0 + k), slice(k0 + k, k0 + k + n_up), up if n_up < k else None))
            k0 += k + n_up
            s += k
        x_l = np.full(N, -np.inf)
        x_l[nx:] = 0.0
        for a in (G, P, c, hl, hu, x_l):
            a.setflags(write=False)
        self.G, self.P, self.c, self.hl, self.hu, self.x_l = G, P, c, hl, hu, x_l
        self.n_slack, self.m, self.N = n_slack, m, N


def stack(b: SplineBasis, cost: SplineCost, equalities: BoundaryConditions, constraints: Sequence,
          soft: bool) -> Problem:
    """The QP of one solve.  Hard rows first, in order; with ``soft``, then each soft constraint as
    lo − s ≤ G x (and, where hi is finite, G x − s ≤ hi) with one slack s ≥ 0 per row: one slack
    relaxes whichever side is violated.  Without ``soft`` every constraint is hard."""
    nx = b.nx
    hard, relaxed = [], []
    for con in constraints:
        r = con.rows(b)
        (relaxed if soft and r.soft else hard).append(r)
    P0, c0 = cost.terms(b)
    A0, rhs = equalities.terms(b)
    if A0 is b.A and EQUALITY_ROW_SCALING:      # unit-norm rows (SplineBasis.As)
        A0, rhs = b.Asf, rhs * b.eq_scale
    m_hard = sum(r.lo.size for r in hard)
    if not relaxed:
        # every row fills all nx columns: no zeroing needed
        G = np.empty((m_hard, nx), order="F")
        hl = np.empty(m_hard)
        hu = np.empty(m_hard)
        _put_hard(hard, G, hl, hu)
        return Problem(P0, c0, A0 if A0 is b.Asf else (b.Af if A0 is b.A else np.asfortranarray(A0)), rhs, G, hl,
                       hu)
    upper = [np.isfinite(r.hi) for r in relaxed]
    lay = _SoftLayout.get(nx, m_hard, relaxed, upper)
    G = lay.G.copy(order="F")
    hl = lay.hl.copy()
    hu = lay.hu.copy()
    _put_hard(hard, G, hl, hu)
    for r, (rows_lo, rows_hi, up) in zip(relaxed, lay.parts):
        G[rows_lo, :nx] = r.G
        hl[rows_lo] = r.lo
        if up is None:                 # every row has a finite upper side
            G[rows_hi, :nx] = r.G
            hu[rows_hi] = r.hi
        elif rows_hi.stop > rows_hi.start:
            G[rows_hi, :nx] = r.G[up]
            hu[rows_hi] = r.hi[up]
    P = lay.P.copy(order="F")
    P[:nx, :nx] = P0
    c = lay.c.copy()
    c[:nx] = c0
    A = np.zeros((A0.shape[0], lay.N), order="F")
    A[:, :nx] = A0
    return Problem(P, c, A, rhs, G, hl, hu, lay.x_l, n_soft=lay.n_slack)


def _put_hard(hard, G, hl, hu) -> None:
    nx = hard[0].G.shape[1] if hard else 0
    k0 = 0
    for r in hard:
        k1 = k0 + r.lo.size
        G[k0:k1, :nx] = r.G
        hl[k0:k1] = r.lo
        hu[k0:k1] = r.hi
        k0 = k1


def solve(pool: SolverPool, b: SplineBasis, prob: Problem) -> Solution:
    """Solve with ``pool``; the solution's ``x`` is the nx spline coefficients, projected onto the
    equalities (eqs. 39–47 to round-off), ``slack_max`` the largest slack."""
    sol = pool.solve(prob)
    if not sol.ok:
        return sol
    A, AAT = (b.As, b.AsAT) if EQUALITY_ROW_SCALING else (b.A, b.AAT)     # the rows stack() handed piqp
    x, sol.eq_residual = project_onto_equalities(sol.x[:b.nx], A, prob.b, AAT)
    if not np.isfinite(x).all():
        return Solution(None, "non-finite solution", sol.solve_ms, sol.iterations)
    sol.x = x
    return sol
