"""Spline QP (eqs. 30–47) and the SwingPlanner (alternating and joint), incl. infeasible cases."""
import math

import numpy as np
import pytest

from services.common.leg_model import LegModel
from services.planning.minjerk import MinJerkPlanner
from services.planning.planner import PlannerParams, SwingPlanner
from services.planning.scenarios import (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, TOE_OFF_KNEE, TOE_OFF_KNEE_VEL,
                                         follow, synthetic_swing)
from services.common.qp import SolverPool
from services.planning.spline_qp import (AngleBounds, BoundaryConditions, SplineBasis, SplineCost, VelocityLimits,
                                         solve, stack)

D = math.radians


class _OneJointQP:
    """One joint's spline QP (eqs. 34–47) with angle bounds and velocity limits at the samples."""

    def __init__(self, lo, hi, ts, state, final, vmax, t0, tf, ref):
        self.basis = b = SplineBasis(np.linspace(t0, tf, 4), ts, 0.4, PlannerParams().jerk_weight)
        self.cost = SplineCost([ref(b.gl_times) if ref is not None else None])
        self.bc = BoundaryConditions([state], [final])
        self.inequalities = [AngleBounds(0, lo, hi), VelocityLimits(0, vmax)]

    def solve(self, soft: bool = False):
        return solve(SolverPool(), self.basis, stack(self.basis, self.cost, self.bc, self.inequalities, soft))


def _qp(lo, hi, ts, state=(D(30), D(200), D(-500)), final=D(2), vmax=D(600), t0=0.1, tf=0.4, ref=None):
    qp = _OneJointQP(lo, hi, ts, state, final, vmax, t0, tf, ref)
    return qp.basis, qp


@pytest.mark.parametrize("seed", range(4))
def test_qp_meets_equalities_to_1e9_and_inequalities_at_samples(seed):
    rng = np.random.default_rng(seed)
    t0, tf = 0.1, 0.4
    ts = t0 + (tf - t0) * np.arange(1, 21) / 20
    # a band that forces the knee up mid-swing, as a toe bound does
    lo = D(0) + D(rng.uniform(20, 50)) * np.sin(np.pi * (ts - t0) / (tf - t0)) ** 2
    hi = np.full(ts.size, D(110))
    state = (D(rng.uniform(20, 40)), D(rng.uniform(-100, 300)), D(rng.uniform(-2000, 2000)))
    var, qp = _qp(lo, hi, ts, state)
    sol = qp.solve()
    assert sol.ok, sol.status
    s = var.spline(sol.x)
    for d in range(3):
        assert abs(s.eval(t0, d) - state[d]) <= 1e-9 * max(1.0, abs(state[d]))
    assert abs(s.eval(tf) - D(2)) <= 1e-9
    assert abs(s.eval(tf - 1e-15, 1)) <= 1e-9 and abs(s.eval(tf - 1e-15, 2)) <= 1e-7
    for kt in var.knots[1:3]:            # C² across the interior knots (eqs. 45–47)
        for d in range(3):
            a = s.eval(kt - 1e-12, d)
            b = s.eval(kt + 1e-12, d)
            assert abs(a - b) <= 1e-6 * max(1.0, abs(a))
    th = s.eval(ts)
    assert np.all(th >= lo - 1e-6) and np.all(th <= hi + 1e-6)
    assert np.all(np.abs(s.eval(ts, 1)) <= D(600) + 1e-6)
    assert sol.eq_residual <= 1e-9


def test_qp_tracks_reference_without_active_bounds():
    mj = MinJerkPlanner().plan(0.4, D(38), D(250), D(-12), D(60))
    ts = np.linspace(0.0, 0.4, 21)[1:]
    st = (mj.knee.eval(0.0), mj.knee.eval(0.0, 1), 0.0)
    var, qp = _qp(np.zeros(20), np.full(20, D(120)), ts, st, t0=0.0, ref=mj.knee.eval)
    sol = qp.solve()
    err = np.max(np.abs(var.spline(sol.x).eval(ts) - mj.knee.eval(ts)))
    assert err < D(6)   # three quintics vs the reference's two, with a little jerk smoothing


def test_infeasible_qp_fails_hard_and_soft_solve_uses_slack():
    ts = np.linspace(0.1, 0.4, 21)[1:]
    # a band at 100–110° up to the landing sample, where θ must be 2°: infeasible as hard bounds
    lo = np.full(20, D(100))
    hi = np.full(20, D(110))
    var, qp = _qp(lo, hi, ts, vmax=D(300), state=(D(30), 0.0, 0.0))
    sol = qp.solve()
    assert not sol.ok
    qp.inequalities[0].soft = True
    soft = qp.solve(soft=True)
    assert soft.ok and soft.slack_max > D(10)
    s = var.spline(soft.x)
    assert np.all(np.abs(s.eval(ts, 1)) <= D(300) + 1e-6)   # hard limits stay hard
    assert s.eval(0.25) > D(35)   # rises towards the band (≈ 47° is the most the limits allow here)
    assert np.all(np.isfinite(s.coeffs))


def test_nan_bounds_are_refused_not_solved():
    ts = np.linspace(0.1, 0.4, 21)[1:]
    lo = np.zeros(20)
    lo[3] = np.nan
    _, qp = _qp(lo, np.full(20, 2.0), ts)
    assert not qp.solve().ok


# ------------------------------------------------------------------ planner
def _forecast(sw, i):
    ft = sw.t[i::10]
    return ft, sw.thigh[i::10], np.full(ft.size, D(2)), sw.hip[i::10], np.full(ft.size, 0.01)


@pytest.mark.parametrize("mode", ["alternating", "joint"])
def test_planner_avoids_a_hip_drop_that_trips_minimum_jerk(mode):
    sw = synthetic_swing(0.06)
    sp = SwingPlanner(params=PlannerParams(mode=mode))
    base = follow(sp, sw, reactive=False)
    r = follow(sp, sw, rate_hz=50.0)
    assert base.min_clearance_m < -0.02       # the baseline would strike the ground
    assert r.min_clearance_m > 0.0            # the planner keeps the foot clear
    assert r.knee[-1] == pytest.approx(D(2), abs=D(0.5))
    assert set(r.statuses) <= {"ok", "soft"}


@pytest.mark.parametrize("mode", ["alternating", "joint"])
def test_normal_walking_stays_close_to_minimum_jerk(mode):
    sw = synthetic_swing(0.0)
    sp = SwingPlanner(params=PlannerParams(mode=mode))
    base = follow(sp, sw, reactive=False)
    r = follow(sp, sw, rate_hz=50.0)
    assert abs(np.degrees(r.knee.max() - base.knee.max())) <= 10.0
    assert abs(np.degrees(r.knee[-1]) - 2.0) <= 2.0


def _plan_once(sp, sw, i=60, **kw):
    sp.reset()
    sp.start_swing(sw.duration_s, (TOE_OFF_KNEE, TOE_OFF_KNEE_VEL, 0.0), (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, 0.0))
    t = sw.t[i]
    ks = (sp.knee.eval(t), sp.knee.eval(t, 1))
    as_ = (sp.ankle.eval(t), sp.ankle.eval(t, 1))
    return sp.plan(t, sw.duration_s, ks, as_, *_forecast(sw, i), **kw)


@pytest.mark.parametrize("mode", ["alternating", "joint"])
def test_hopeless_forecast_gives_soft_plan_or_reuse_and_counts(mode):
    sw = synthetic_swing(0.0)
    sw.hip[:] = 0.45                            # no knee or ankle angle clears the ground
    sp = SwingPlanner(params=PlannerParams(mode=mode, soft_fallback=True))
    res = _plan_once(sp, sw)
    assert res.status == "soft"
    assert sp.soft_count == 1
    assert np.all(np.isfinite(res.knee.coeffs)) and np.all(np.isfinite(res.ankle.coeffs))
    # soft moves towards safety: more knee flexion than minimum jerk in the constrained half
    ts = res.sample_s[res.sample_s <= res.swing_time_s + 0.5 * (res.swing_duration_s - res.swing_time_s)]
    assert np.mean(res.knee.eval(ts)) > np.mean(res.reference.knee.eval(ts))

    sp2 = SwingPlanner(params=PlannerParams(mode=mode, soft_fallback=False))
    res2 = _plan_once(sp2, sw)
    assert res2.status == "reused"
    assert sp2.qp_failures >= 1
    # the last valid trajectory (here the minimum-jerk start) is what comes back
    t = np.linspace(res2.swing_time_s, res2.swing_duration_s, 7)
    np.testing.assert_allclose(res2.knee.eval(t), res2.reference.knee.eval(t))


def test_plan_result_and_bounds_message():
    sw = synthetic_swing(0.04)
    sp = SwingPlanner()
    res = _plan_once(sp, sw)
    msg = res.bounds_msg(12.3, 4)
    assert msg is not None and len(msg.sample_s) == sp.p.n_samples
    assert len(msg.knee.lower) == sp.p.n_samples and msg.knee.path
    # applied knee bounds (deg) contain the planned knee at the samples
    kd = np.degrees(res.knee.eval(res.sample_s))
    lo, hi = np.asarray(msg.knee.lower), np.asarray(msg.knee.upper)
    assert np.all(kd >= lo - 1e-4) and np.all(kd <= hi + 1e-4)


def test_planner_is_deterministic():
    sw = synthetic_swing(0.05)
    a = _plan_once(SwingPlanner(), sw)
    b = _plan_once(SwingPlanner(), sw)
    np.testing.assert_array_equal(a.knee.coeffs, b.knee.coeffs)
    np.testing.assert_array_equal(a.ankle.coeffs, b.ankle.coeffs)


def test_planner_refuses_bad_input():
    sw = synthetic_swing(0.0)
    sp = SwingPlanner()
    ft, th, sth, zh, szh = _forecast(sw, 50)
    zh = zh.copy()
    zh[3] = np.nan
    with pytest.raises(ValueError):
        sp.plan(0.05, 0.4, (0.5, 0.0), (0.0, 0.0), ft, th, sth, zh, szh)
    with pytest.raises(ValueError):
        sp.plan(0.05, 0.4, (float("nan"), 0.0), (0.0, 0.0), *_forecast(sw, 50))
    with pytest.raises(ValueError):
        sp.plan(0.05, -1.0, (0.5, 0.0), (0.0, 0.0), *_forecast(sw, 50))
    with pytest.raises(ValueError):
        PlannerParams(mode="bogus")


def test_uncertainty_margin_raises_clearance_in_joint_mode():
    sw = synthetic_swing(0.03)
    model = LegModel()
    clear = {}
    for unc in ("off", "on"):
        sp = SwingPlanner(params=PlannerParams(mode="joint", uncertainty_margin=unc, uncertainty_k=2.0))
        res = _plan_once(sp, sw, i=40)
        ts = res.sample_s[res.sample_s <= 0.22]
        P = model.planar(np.interp(ts, sw.t, sw.thigh), np.interp(ts, sw.t, sw.hip),
                         res.knee.eval(ts), res.ankle.eval(ts))
        clear[unc] = float(np.min(np.minimum(P["toe"][:, 2], P["heel"][:, 2])))
    assert clear["on"] > clear["off"] + 0.005


@pytest.mark.parametrize("mode", ["alternating", "joint"])
def test_planner_output_meets_start_and_landing_states(mode):
    sw = synthetic_swing(0.05)
    sp = SwingPlanner(params=PlannerParams(mode=mode))
    i = 70
    res = _plan_once(sp, sw, i=i)
    assert res.status == "ok"
    t0, tf = res.swing_time_s, res.swing_duration_s
    ref = res.reference
    for s, r in ((res.knee, ref.knee), (res.ankle, ref.ankle)):
        # start: the state handed in (θ, ω measured; α from the plan in force, here the baseline)
        for d in range(3):
            assert s.eval(t0, d) == pytest.approx(r.eval(t0, d), abs=1e-9 * max(1.0, abs(r.eval(t0, d))))
        assert s.eval(tf) == pytest.approx(r.eval(tf), abs=1e-9)
        assert abs(s.eval(tf - 1e-13, 1)) < 1e-8
    # the predicted clearance over the constrained half holds (joint: within the SQP tolerance)
    assert res.clearance_min_m >= -sp.p.sqp_tol_m
