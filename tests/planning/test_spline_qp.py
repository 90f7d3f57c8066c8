"""The spline QP's pieces and :func:`stack` (eqs. 34–47), the exact-penalty soft rows, and the QP layer.

The reference for the stacking is the plain form: every piece's rows given slack columns by
``hstack``.  The exact penalty: on a feasible problem the soft problem returns the hard
solution (zero slack); on an infeasible one it returns a plan with slack where the hard solve fails.
"""
import math

import numpy as np
import pytest

from services.common.qp import Problem, SolverPool
from services.planning.spline import PiecewiseQuintic
from services.planning.spline_qp import (SLACK_TOL, AngleBounds, BoundaryConditions, HeelFirst, LinearClearance,
                                         SplineBasis, SplineCost, VelocityLimits, check_knots, solve, stack)

D = math.radians


def _ref_spline(rng):
    kn = np.sort(rng.uniform(0.0, 0.5, 3))
    kn = np.array([0.0, kn[0] + 0.01, kn[1] + 0.05, 0.6])
    return PiecewiseQuintic(kn, rng.normal(size=(3, 6)) * 0.3)


def _cycle(rng, n, shortest=0.05):
    t0 = float(rng.uniform(0.0, 0.3))
    tf = t0 + float(rng.uniform(shortest, 0.4))
    ts = t0 + (tf - t0) * np.arange(1, n + 1) / n
    return t0, tf, ts


def _one_joint(rng, soft_case: bool):
    """An alternating-mode QP: path bounds (soft in the soft case) inside hard joint limits."""
    n = int(rng.integers(6, 31))
    t0, tf, ts = _cycle(rng, n)
    b = SplineBasis(np.linspace(t0, tf, 4), ts, 0.4, 1e-7)
    ref = _ref_spline(rng)
    cost = SplineCost([ref.eval(b.gl_times) if rng.random() < 0.7 else None])
    bc = BoundaryConditions([tuple(rng.normal(size=3) * (0.5, 4, 40))], [D(2)])
    lo = rng.uniform(-0.3, 0.3, n)
    hi = lo + rng.uniform(0.0, 1.0, n)
    if soft_case:
        hi[rng.random(n) < 0.3] = np.inf
        cons = [AngleBounds(0, -1.0, 2.0), VelocityLimits(0, D(600)), AngleBounds(0, lo, hi, soft=True)]
    else:
        cons = [AngleBounds(0, lo, hi), VelocityLimits(0, D(600))]
    return b, cost, bc, cons


def _two_joints(rng, trust=0.5, shortest=0.05):
    """A joint-mode SQP step: velocity limits, heel first, trust region (± ``trust``), toe and heel clearance."""
    n = 20
    t0, tf, ts = _cycle(rng, n, shortest)
    b = SplineBasis(np.linspace(t0, tf, 4), ts, 0.4, 1e-7, joints=2)
    cost = SplineCost([_ref_spline(rng).eval(b.gl_times), _ref_spline(rng).eval(b.gl_times)])
    bc = BoundaryConditions([(0.6, 4.0, 0.0), (-0.2, 1.0, 0.0)], [D(2), D(-5)])
    ground = ts <= t0 + 0.5 * (tf - t0) + 1e-12
    hf = np.arange(n) >= int(rng.integers(10, n + 1))
    cons = [VelocityLimits(0, D(600)), VelocityLimits(1, D(400))]
    if hf.any():
        cons.append(HeelFirst(hf, rng.normal(size=int(hf.sum())) * 0.1))
    for j in (0, 1):
        lin = rng.normal(size=n) * 0.3
        cons.append(AngleBounds(j, lin - trust, lin + trust))
    m = int(ground.sum())
    for _ in ("toe", "heel"):
        cons.append(LinearClearance(ground, rng.normal(size=m) * 0.3, rng.normal(size=m) * 0.1,
                                    rng.normal(size=m) * 0.05))
    return b, cost, bc, cons


def _hstacked(b, cost, bc, cons, soft):
    """The problem by stacking each piece's rows and giving the soft ones slack columns (the reference)."""
    P, c = cost.terms(b)
    A, rhs = bc.terms(b)
    norm = np.linalg.norm(A, axis=1)            # piqp gets each equality row (and its rhs) at unit norm
    A, rhs = A / norm[:, None], rhs / norm
    rows = [con.rows(b) for con in cons]
    hard = [r for r in rows if not (soft and r.soft)]
    relaxed = [r for r in rows if soft and r.soft]
    ns = sum(r.lo.size for r in relaxed)
    N = b.nx + ns
    G, lo, hi = [], [], []
    for r in hard:
        G.append(np.hstack([r.G, np.zeros((r.lo.size, ns))]))
        lo.append(r.lo)
        hi.append(r.hi)
    Pf = np.zeros((N, N))
    Pf[:b.nx, :b.nx] = P
    cf = np.concatenate([c, np.zeros(ns)])
    s = 0
    for r in relaxed:
        k = r.lo.size
        E = np.zeros((k, ns))
        E[np.arange(k), s + np.arange(k)] = 1.0
        G.append(np.hstack([r.G, E]))
        lo.append(r.lo)
        hi.append(np.full(k, np.inf))
        up = np.isfinite(r.hi)
        G.append(np.hstack([r.G[up], -E[up]]))
        lo.append(np.full(int(up.sum()), -np.inf))
        hi.append(r.hi[up])
        Pf[b.nx + s + np.arange(k), b.nx + s + np.arange(k)] = 2 * r.penalty
        cf[b.nx + s:b.nx + s + k] = r.penalty_l1
        s += k
    return Pf, cf, np.hstack([A, np.zeros((A.shape[0], ns))]), rhs, np.vstack(G), np.concatenate(lo), np.concatenate(hi)


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("kind", ["one", "one_soft", "two", "two_soft"])
def test_stack_is_the_hstacked_problem(seed, kind):
    rng = np.random.default_rng(seed)
    soft = kind.endswith("soft")
    pieces = _two_joints(rng) if kind.startswith("two") else _one_joint(rng, soft)
    prob = stack(*pieces, soft=soft)
    want = _hstacked(*pieces, soft=soft)
    for name, g, w in zip(("P", "c", "A", "b", "G", "h_l", "h_u"), (prob.P, prob.c, prob.A, prob.b, prob.G,
                                                                   prob.h_l, prob.h_u), want):
        assert g.shape == w.shape, f"{name}: {g.shape} != {w.shape}"
        if name in ("A", "b"):                  # the row scale is formed another way (span powers): to rounding
            np.testing.assert_allclose(g, w, rtol=1e-13, atol=1e-15, err_msg=name)
        else:
            np.testing.assert_array_equal(g, w, err_msg=name)
    assert prob.P.flags.f_contiguous and prob.A.flags.f_contiguous and prob.G.flags.f_contiguous
    if soft:
        assert prob.n_soft > 0 and prob.x_l is not None
        assert np.all(prob.x_l[:pieces[0].nx] == -np.inf) and np.all(prob.x_l[pieces[0].nx:] == 0.0)
    else:
        assert prob.n_soft == 0 and prob.x_l is None


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("kind", ["one_soft", "two"])
def test_exact_penalty_returns_the_hard_solution_when_one_exists(seed, kind):
    rng = np.random.default_rng(50 + seed)
    # the hard rows alone (limits, trust region) must leave a solution: a wide trust region, time to land
    pieces = _two_joints(rng, trust=5.0, shortest=0.25) if kind == "two" else _one_joint(rng, True)
    pool = SolverPool(eps=1e-12, max_iter=200)          # tight: compare solutions, not tolerances
    hard = solve(pool, pieces[0], stack(*pieces, soft=False))
    soft = solve(pool, pieces[0], stack(*pieces, soft=True))
    assert soft.ok
    if hard.ok:
        assert soft.slack_max <= SLACK_TOL
        np.testing.assert_allclose(soft.x, hard.x, atol=1e-5)
    else:
        assert soft.slack_max > SLACK_TOL             # infeasible: the slack says so


def test_soft_solve_moves_towards_an_unreachable_band():
    ts = np.linspace(0.1, 0.4, 21)[1:]
    b = SplineBasis(np.linspace(0.1, 0.4, 4), ts, 0.4, 1e-7)
    cost, bc = SplineCost([None]), BoundaryConditions([(D(30), 0.0, 0.0)], [D(2)])
    band = AngleBounds(0, D(100), D(110), soft=True)          # must end at 2°: infeasible as hard bounds
    cons = [VelocityLimits(0, D(300)), band]
    pool = SolverPool()
    assert not solve(pool, b, stack(b, cost, bc, cons, soft=False)).ok
    sol = solve(pool, b, stack(b, cost, bc, cons, soft=True))
    assert sol.ok and sol.slack_max > D(10)
    s = b.spline(sol.x)
    assert np.all(np.abs(s.eval(ts, 1)) <= D(300) + 1e-6)     # hard limits stay hard
    assert abs(s.eval(0.4) - D(2)) <= 1e-9 and sol.eq_residual <= 1e-9


def test_pooled_solver_gives_a_new_solvers_solution():
    pool = SolverPool()
    for seed in range(6):
        for soft in (False, True):
            pieces = _one_joint(np.random.default_rng(100 + seed), soft)
            a = solve(SolverPool(), pieces[0], stack(*pieces, soft=soft))
            b = solve(pool, pieces[0], stack(*pieces, soft=soft))
            assert a.status == b.status
            if a.ok:
                assert np.array_equal(a.x, b.x) and a.slack_max == b.slack_max


def test_problem_defects_are_named_not_solved():
    rng = np.random.default_rng(3)
    prob = stack(*_one_joint(rng, False), soft=False)
    bad = Problem(prob.P, prob.c, prob.A, prob.b, prob.G, prob.h_l.copy(), prob.h_u.copy())
    bad.h_l[2] = np.nan
    assert SolverPool().solve(bad).status == "non-finite problem data"
    bad.h_l[2] = bad.h_u[2] + 1.0
    assert SolverPool().solve(bad).status == "crossed bounds"
    with pytest.raises(ValueError, match="reuse"):
        SolverPool(reuse="sometimes")


def test_knots_must_be_four_increasing_finite_values():
    assert check_knots([0.1, 0.2, 0.3, 0.4]).shape == (4,)
    for k in ([0.1, 0.3, 0.2, 0.4], [0.1, 0.2, np.nan, 0.4], [0.1, 0.2, 0.4]):
        with pytest.raises(ValueError, match="increasing"):
            check_knots(k)
