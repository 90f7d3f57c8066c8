"""The cycle's shortcuts give exactly what the general routines give (issue 6: faster, same numbers).

Splines (eqs. 30–33): ``state``, ``eval_array``, ``eval_pair`` and ``trusted`` against ``eval`` and a
straightforward basis evaluation; the toe/heel helpers (eqs. 27–28 geometry) against ``point_height`` /
``point_height_grad``; ``clip_intervals`` with a scalar free side; the planner's knot vector.
"""
import math

import numpy as np
import pytest

from services.common.leg_model import LegParams
from services.common.leg_model import foot_heights, foot_heights_grads, foot_thigh_grads, point_height, point_height_grad
from services.planning.ik_bounds import clip_intervals
from services.planning.planner import _knots4
from services.planning.spline import PiecewiseQuintic, basis

LEG = LegParams()


def _spline(rng, ns=None):
    ns = ns or int(rng.integers(1, 5))
    kn = np.cumsum(rng.uniform(0.01, 0.3, ns + 1)) + rng.uniform(0.0, 0.5)
    return PiecewiseQuintic(kn, rng.normal(size=(ns, 6)) * 10 ** rng.uniform(-2, 1))


@pytest.mark.parametrize("seed", range(5))
def test_spline_fast_evaluations_equal_eval(seed):
    rng = np.random.default_rng(seed)
    for _ in range(100):
        s = _spline(rng)
        kn = s.knots
        t = rng.uniform(kn[0] - 0.1, kn[-1] + 0.1, int(rng.integers(1, 40)))
        t[0] = kn[-1]
        for d in range(6):
            assert np.array_equal(s.eval_array(t, d), s.eval(t, d))
        # a plain evaluation: τ basis times coefficients, divided by ΔT^d; clamped, zero past the end
        tc = np.clip(t, kn[0], kn[-1])
        seg = np.clip(np.searchsorted(kn, tc, side="right") - 1, 0, len(kn) - 2)
        tau = (tc - kn[seg]) / np.diff(kn)[seg]
        for d in range(3):
            plain = np.einsum("nj,nj->n", basis(tau, d), s.coeffs[seg]) / np.diff(kn)[seg] ** d
            if d:
                plain[t > kn[-1]] = 0.0
            np.testing.assert_allclose(s.eval(t, d), plain, rtol=1e-12, atol=1e-9)
        for tt in list(t[:4]) + [kn[0], kn[-1], kn[-1] + 0.5]:
            assert s.state(tt) == (s.eval(tt, 0), s.eval(tt, 1), s.eval(tt, 2))
        tr = PiecewiseQuintic.trusted(s.knots.copy(), s.coeffs.copy())
        assert np.array_equal(tr.eval(t), s.eval(t)) and tr.state(t[0]) == s.state(t[0])
    with pytest.raises(ValueError, match="NaN"):
        s.state(float("nan"))


@pytest.mark.parametrize("seed", range(3))
def test_eval_pair_equals_two_evals(seed):
    rng = np.random.default_rng(10 + seed)
    for _ in range(100):
        a = _spline(rng, 3)
        b = PiecewiseQuintic(a.knots.copy(), rng.normal(size=(3, 6)))
        c = PiecewiseQuintic(a.knots + 0.01, rng.normal(size=(3, 6)))   # other knots: no sharing
        t = rng.uniform(a.knots[0] - 0.05, a.knots[-1] + 0.05, 20)
        for x, y in ((a, b), (a, c)):
            u, v = PiecewiseQuintic.eval_pair(x, y, t)
            assert np.array_equal(u, x.eval(t)) and np.array_equal(v, y.eval(t))


def test_foot_helpers_equal_point_height_and_its_gradient():
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(1, 30))
        th, zh = rng.uniform(-0.4, 0.7, n), rng.uniform(0.7, 1.0, n)
        k, a = rng.uniform(0.0, 2.0, n), rng.uniform(-0.5, 0.4, n)
        toe, heel = foot_heights(LEG, th, zh, k, a)
        assert np.array_equal(toe, point_height(LEG, th, zh, k, a, "toe"))
        assert np.array_equal(heel, point_height(LEG, th, zh, k, a, "heel"))
        for (z, gk, ga), pt in zip(foot_heights_grads(LEG, th, zh, k, a), ("toe", "heel")):
            g = point_height_grad(LEG, th, zh, k, a, pt)
            assert np.array_equal(z, point_height(LEG, th, zh, k, a, pt))
            assert np.array_equal(gk, g[0]) and np.array_equal(ga, g[1])
        for dth, pt in zip(foot_thigh_grads(LEG, th, k, a), ("toe", "heel")):
            assert np.array_equal(dth, point_height_grad(LEG, th, zh, k, a, pt)[2])


def test_clip_intervals_scalar_free_side_equals_an_infinite_array():
    rng = np.random.default_rng(4)
    for _ in range(300):
        n, m = int(rng.integers(1, 20)), int(rng.integers(1, 4))
        lo = np.sort(rng.uniform(-1, 1, (n, m)), axis=1)
        hi = lo + rng.uniform(0, 0.3, (n, m))
        lo[rng.random((n, m)) < 0.2] = np.nan
        hi[np.isnan(lo)] = np.nan
        f = rng.uniform(-1, 1, n)
        for got, want in ((clip_intervals(lo, hi, f, np.inf), clip_intervals(lo, hi, f, np.full(n, np.inf))),
                          (clip_intervals(lo, hi, -np.inf, f), clip_intervals(lo, hi, np.full(n, -np.inf), f))):
            for g, w in zip(got, want):
                assert g.shape == w.shape and np.array_equal(g, w, equal_nan=True)


def test_knots_are_linspace():
    rng = np.random.default_rng(5)
    for _ in range(20000):
        t0 = 0.0 if rng.random() < 0.1 else float(rng.uniform(0, 0.5))
        tf = t0 + float(rng.uniform(1e-4, 0.8))
        assert np.array_equal(_knots4(t0, tf), np.linspace(t0, tf, 4))
    assert math.isclose(_knots4(0.1, 0.4)[1], 0.2)
