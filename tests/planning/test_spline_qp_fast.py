"""The fast spline-QP assembly (pieces writing into the problem arrays, pooled solvers) against stacking.

The reference here is the straightforward form of eqs. 34–47: every piece's full-width
block (``terms`` / ``equality`` / ``inequality``) summed or stacked, the soft rows
given slack columns by ``hstack``.  :meth:`SplineQP.problem` must hand piqp the same
numbers, bit for bit, and a pooled solver the same solution as a new one.
"""
import math

import numpy as np
import pytest

from services.planning.spline import PiecewiseQuintic
from services.planning.spline_qp import (AngleBounds, AngleCost, Continuity, CycleQP, FinalState, InitialState,
                                         JerkCost, JointVar, LinearClearance, SolverPool, SplineQP, VelocityLimits)

D = math.radians


def _stacked(qp: SplineQP, soft: bool):
    """The problem by stacking full-width blocks (the pre-issue-6 assembly)."""
    P, c, A, b, ineqs = qp.matrices()
    nx = qp.nx
    soft_rows = [(G, lo, hi, con) for (G, lo, hi), con in ineqs if soft and con.soft]
    hard_rows = [(G, lo, hi) for (G, lo, hi), con in ineqs if not (soft and con.soft)]
    n_slack = sum(G.shape[0] for G, _, _, _ in soft_rows)
    n = nx + n_slack
    Pf = np.zeros((n, n))
    Pf[:nx, :nx] = P
    cf = np.zeros(n)
    cf[:nx] = c
    rows, lo_all, hi_all = [], [], []
    for G, lo, hi in hard_rows:
        rows.append(np.hstack([G, np.zeros((G.shape[0], n_slack))]))
        lo_all.append(lo)
        hi_all.append(hi)
    si = nx
    for G, lo, hi, con in soft_rows:
        m = G.shape[0]
        E = np.zeros((m, n_slack))
        E[np.arange(m), si - nx + np.arange(m)] = 1.0
        rows.append(np.hstack([G, E]))
        lo_all.append(lo)
        hi_all.append(np.full(m, np.inf))
        has_hi = np.isfinite(hi)
        if has_hi.any():
            rows.append(np.hstack([G[has_hi], -E[has_hi]]))
            lo_all.append(np.full(int(has_hi.sum()), -np.inf))
            hi_all.append(hi[has_hi])
        Pf[np.arange(si, si + m), np.arange(si, si + m)] = 2 * con.penalty
        cf[si:si + m] = con.penalty_l1
        si += m
    Af = np.hstack([A, np.zeros((A.shape[0], n_slack))])
    G_all = np.vstack(rows) if rows else np.zeros((0, n))
    x_l = None
    if n_slack:
        x_l = np.full(n, -np.inf)
        x_l[nx:] = 0.0
    return Pf, cf, Af, b, G_all, np.concatenate(lo_all), np.concatenate(hi_all), x_l, A


def _ref_spline(rng):
    kn = np.sort(rng.uniform(0.0, 0.5, 3))
    kn = np.array([0.0, kn[0] + 0.01, kn[1] + 0.05, 0.6])
    return PiecewiseQuintic(kn, rng.normal(size=(3, 6)) * 0.3)


def _alternating_qp(rng, soft_case: bool, pool=None):
    t0 = float(rng.uniform(0.0, 0.3))
    tf = t0 + float(rng.uniform(0.05, 0.4))
    n = int(rng.integers(6, 31))
    ts = t0 + (tf - t0) * np.arange(1, n + 1) / n
    var = JointVar("joint", np.linspace(t0, tf, 4))
    ref = _ref_spline(rng)
    costs = [AngleCost(var, 0.4, ref.eval if rng.random() < 0.7 else None), JerkCost(var, 0.4, 1e-7)]
    eqs = [InitialState(var, tuple(rng.normal(size=3) * (0.5, 4, 40))), FinalState(var, D(2)), Continuity(var)]
    lo = rng.uniform(-0.3, 0.3, n)
    hi = lo + rng.uniform(0.0, 1.0, n)
    if soft_case:
        hi[rng.random(n) < 0.3] = np.inf
        ineqs = [AngleBounds(var, ts, lo, hi, soft=True), AngleBounds(var, ts, np.full(n, -1.0), np.full(n, 2.0)),
                 VelocityLimits(var, ts, D(600))]
    else:
        ineqs = [AngleBounds(var, ts, lo, hi), VelocityLimits(var, ts, D(600))]
    return SplineQP(18, costs, eqs, ineqs, pool=pool)


def _joint_qp(rng, pool=None):
    t0 = float(rng.uniform(0.0, 0.3))
    tf = t0 + float(rng.uniform(0.05, 0.4))
    n = 20
    ts = t0 + (tf - t0) * np.arange(1, n + 1) / n
    knots = np.linspace(t0, tf, 4)
    kv, av = JointVar("knee", knots, 0), JointVar("ankle", knots, 18)
    rk, ra = _ref_spline(rng), _ref_spline(rng)
    ground = ts <= t0 + 0.5 * (tf - t0) + 1e-12
    hf = np.arange(n) >= int(rng.integers(10, n + 1))
    costs = [AngleCost(kv, 0.4, rk.eval), AngleCost(av, 0.4, ra.eval), JerkCost(kv, 0.4, 1e-7),
             JerkCost(av, 0.4, 1e-7)]
    eqs = [InitialState(kv, (0.6, 4.0, 0.0)), FinalState(kv, D(2)), Continuity(kv),
           InitialState(av, (-0.2, 1.0, 0.0)), FinalState(av, D(-5)), Continuity(av)]
    ineqs = [VelocityLimits(kv, ts, D(600)), VelocityLimits(av, ts, D(400))]
    if hf.any():
        one = np.ones(int(hf.sum()))
        ineqs.append(LinearClearance(kv, av, ts[hf], -one, one, rng.normal(size=one.size) * 0.1))
    for var in (kv, av):
        lin = rng.normal(size=n) * 0.3
        ineqs.append(AngleBounds(var, ts, lin - 0.5, lin + 0.5))
    tg = ts[ground]
    for _ in ("toe", "heel"):
        m = tg.size
        ineqs.append(LinearClearance(kv, av, tg, rng.normal(size=m) * 0.3, rng.normal(size=m) * 0.1,
                                     rng.normal(size=m) * 0.05))
    return SplineQP(36, costs, eqs, ineqs, pool=pool)


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("kind", ["alternating", "alternating_soft", "joint", "joint_soft"])
def test_problem_is_the_stacked_problem_bit_for_bit(seed, kind):
    rng = np.random.default_rng(seed)
    qp = _joint_qp(rng) if kind.startswith("joint") else _alternating_qp(rng, kind.endswith("soft"))
    soft = kind.endswith("soft")
    got = qp.problem(soft)
    want = _stacked(qp, soft)
    names = ("P", "c", "A", "b", "G", "h_l", "h_u", "x_l", "A (projection)")
    for name, g, w in zip(names, got, want):
        if w is None:
            assert g is None, name
            continue
        assert g.shape == w.shape, f"{name}: {g.shape} != {w.shape}"
        assert np.array_equal(g, w), f"{name} differs by {np.max(np.abs(np.nan_to_num(g - w)))}"
    P, _, Af, _, G = got[:5]
    assert P.flags.f_contiguous and Af.flags.f_contiguous and G.flags.f_contiguous
    assert got[8].flags.c_contiguous
    if soft:
        assert got[0].shape[0] > qp.nx            # the soft case really has slacks


@pytest.mark.parametrize("kind", ["alternating", "alternating_soft", "joint", "joint_soft"])
def test_pooled_solver_gives_the_new_solvers_solution(kind):
    pool = SolverPool()
    soft = kind.endswith("soft")

    def make(seed, p):
        rng = np.random.default_rng(100 + seed)
        return _joint_qp(rng, p) if kind.startswith("joint") else _alternating_qp(rng, soft, p)

    for seed in range(8):
        a = make(seed, None).solve(soft)
        b = make(seed, pool).solve(soft)
        assert a.status == b.status
        if a.ok:
            assert np.array_equal(a.x, b.x)
            assert a.eq_residual == b.eq_residual and a.slack_max == b.slack_max
    assert pool._solvers                      # the pool was used


def test_joint_var_spline_refuses_non_finite_coefficients():
    var = JointVar("knee", np.linspace(0.1, 0.4, 4))
    x = np.zeros(18)
    s = var.spline(x)
    assert s.eval(0.2) == 0.0 and s.knots is not var.knots
    x[4] = np.nan
    with pytest.raises(ValueError, match="finite"):
        var.spline(x)
    with pytest.raises(ValueError, match="increasing"):
        JointVar("knee", np.array([0.1, 0.3, 0.2, 0.4]))


# ------------------------------------------------------------------ the planner's cycle QPs
def _same(got, want):
    names = ("P", "c", "A", "b", "G", "h_l", "h_u", "x_l", "A (projection)")
    for name, g, w in zip(names, got, want):
        if w is None:
            assert g is None, name
            continue
        g = np.asarray(g)
        assert g.shape == w.shape, f"{name}: {g.shape} != {w.shape}"
        assert np.array_equal(g, w), f"{name} differs by {np.max(np.abs(np.nan_to_num(g - w)))}"


def _cycle(rng, n=20):
    t0 = float(rng.uniform(0.0, 0.3))
    tf = t0 + float(rng.uniform(0.05, 0.4))
    ts = t0 + (tf - t0) * np.arange(1, n + 1) / n
    return t0, tf, ts, np.linspace(t0, tf, 4)


@pytest.mark.parametrize("seed", range(10))
def test_cycle_qp_one_joint_is_the_pieces_problem(seed):
    rng = np.random.default_rng(200 + seed)
    n = int(rng.integers(6, 31))
    t0, tf, ts, knots = _cycle(rng, n)
    D_, w = 0.42, 1e-7
    var = JointVar("joint", knots)
    cq = CycleQP(var, ts, D_, w, SolverPool())
    ref = _ref_spline(rng)
    ref_gl = ref.eval(var.gl_times()) if seed % 3 else None
    state, final = tuple(rng.normal(size=3) * (0.5, 4, 40)), D(2)
    lo = rng.uniform(-0.3, 0.3, n)
    hi = lo + rng.uniform(0.0, 1.0, n)
    vmax = D(600)
    costs = [AngleCost(var, D_, ref.eval if ref_gl is not None else None, ref_gl=ref_gl), JerkCost(var, D_, w)]
    eqs = [InitialState(var, state), FinalState(var, final), Continuity(var)]
    c = cq.linear(ref_gl)
    hard = SplineQP(18, costs, eqs, [AngleBounds(var, ts, lo, hi), VelocityLimits(var, ts, vmax)])
    _same(cq.joint_problem(c, state, final, lo, hi, vmax), hard.problem(False))
    hi_soft = hi.copy()
    hi_soft[rng.random(n) < 0.3] = np.inf
    lim_lo, lim_hi = np.full(n, -1.0), np.full(n, 2.0)
    soft = SplineQP(18, costs, eqs, [AngleBounds(var, ts, lo, hi_soft, soft=True), AngleBounds(var, ts, lim_lo, lim_hi),
                                     VelocityLimits(var, ts, vmax)])
    for _ in range(2):             # the second time from the cached soft layout
        _same(cq.joint_soft_problem(c, state, final, lo, hi_soft, lim_lo, lim_hi, vmax), soft.problem(True))
    a, b = cq.solve_joint(c, state, final, lo, hi, vmax), hard.solve()
    assert a.status == b.status and (not a.ok or np.array_equal(a.x, b.x))


@pytest.mark.parametrize("seed", range(10))
def test_pair_qp_is_the_pieces_problem(seed):
    rng = np.random.default_rng(300 + seed)
    n = 20
    t0, tf, ts, knots = _cycle(rng, n)
    D_, w = 0.4, 1e-7
    kv, av = JointVar("knee", knots, 0), JointVar("ankle", knots, 18)
    var = JointVar("joint", knots)
    cq = CycleQP(var, ts, D_, w, SolverPool())
    ground = ts <= t0 + 0.5 * (tf - t0) + 1e-12
    if seed == 3:
        ground[:] = False                      # no ground rows
    hf = np.arange(n) >= (int(rng.integers(10, n + 1)) if seed != 4 else n)
    tg, thf = ts[ground], ts[hf]
    pq = cq.pair(thf if hf.any() else None, tg if tg.size else None)
    rk, ra = _ref_spline(rng), _ref_spline(rng)
    gl = kv.gl_times()
    rgk, rga = rk.eval(gl), ra.eval(gl)
    ks, as_ = (0.6, 4.0, 1.0), (-0.2, 1.0, -3.0)
    kF, aF = D(2), D(-5)
    vk, va = D(600), D(400)
    costs = [AngleCost(kv, D_, rk.eval, ref_gl=rgk), AngleCost(av, D_, ra.eval, ref_gl=rga), JerkCost(kv, D_, w),
             JerkCost(av, D_, w)]
    eqs = [InitialState(kv, ks), FinalState(kv, kF), Continuity(kv), InitialState(av, as_), FinalState(av, aF),
           Continuity(av)]
    hf_rhs = rng.normal(size=int(hf.sum())) * 0.1
    for it in range(3):                         # SQP iterates share the buffers
        ineqs = [VelocityLimits(kv, ts, vk), VelocityLimits(av, ts, va)]
        if hf.any():
            one = np.ones(int(hf.sum()))
            ineqs.append(LinearClearance(kv, av, thf, -one, one, hf_rhs))
        trust = []
        for v in (kv, av):
            lin = rng.normal(size=n) * 0.3
            ineqs.append(AngleBounds(v, ts, lin - 0.5, lin + 0.5))
            trust += [lin - 0.5, lin + 0.5]
        lin_rows = []
        if tg.size:
            for _ in ("toe", "heel"):
                m = tg.size
                g = (rng.normal(size=m) * 0.3, rng.normal(size=m) * 0.1, rng.normal(size=m) * 0.05)
                ineqs.append(LinearClearance(kv, av, tg, *g))
                lin_rows.append(g)
        qp = SplineQP(36, costs, eqs, ineqs)
        args = (cq.linear(rgk), cq.linear(rga), ks, kF, as_, aF, vk, va, hf_rhs, tuple(trust), lin_rows)
        for soft in ((False, True) if it != 1 else (True, False)):
            _same(pq.problem(*args, soft=soft), qp.problem(soft))
        a, b = pq.solve(*args, soft=False), qp.solve()
        assert a.status == b.status and (not a.ok or np.array_equal(a.x, b.x))
