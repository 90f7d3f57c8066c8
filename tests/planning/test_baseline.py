"""Spline, minimum-jerk baseline and command limiter."""
import math

import msgspec
import numpy as np
import pytest

from schemas.messages import Spline
from services.planning.minjerk import MinJerkParams, MinJerkPlanner
from services.common.safety import CommandLimiter, JointLimits
from services.planning.spline import PiecewiseQuintic, quintic_boundary

D = math.radians


# ------------------------------------------------------------------ quintic
@pytest.mark.parametrize("seed", range(5))
def test_quintic_boundary_meets_both_states(seed):
    rng = np.random.default_rng(seed)
    x0, xF = rng.normal(size=3), rng.normal(size=3)
    T = rng.uniform(0.05, 0.6)
    c = quintic_boundary(*x0, *xF, T)
    s = PiecewiseQuintic(np.array([1.0, 1.0 + T]), c[None])
    for d in range(3):
        assert s.eval(1.0, d) == pytest.approx(x0[d], abs=1e-9)
        assert s.eval(1.0 + T - 1e-12, d) == pytest.approx(xF[d], abs=1e-6)


def test_quintic_rest_to_rest_is_the_classic_minimum_jerk_profile():
    # θ(τ) = h (10τ³ − 15τ⁴ + 6τ⁵): peak velocity 15h/(8T) at mid-time.
    h, T = 0.7, 0.4
    c = quintic_boundary(0, 0, 0, h, 0, 0, T)
    np.testing.assert_allclose(c, [0, 0, 0, 10 * h, -15 * h, 6 * h], atol=1e-12)


def test_quintic_boundary_minimises_jerk_among_admissible_curves():
    # τ³(1−τ)³ and τ³(1−τ)³τ vanish with their first two derivatives at both ends, so
    # adding them keeps every boundary condition; the minimum-jerk quintic must be cheaper.
    T = 0.3
    c = quintic_boundary(0.1, 1.0, -2.0, 0.5, 0.0, 0.0, T)
    base = np.polynomial.Polynomial(c)
    bump = np.polynomial.Polynomial([0, 0, 0, 1]) * np.polynomial.Polynomial([1, -1]) ** 3
    tau = np.linspace(0, 1, 4001)

    def jerk_cost(poly):
        return np.trapezoid(poly.deriv(3)(tau) ** 2, tau) / T ** 5

    j0 = jerk_cost(base)
    for eps in (-0.5, -0.05, 0.05, 0.5):
        for extra in (bump, bump * np.polynomial.Polynomial([0, 1])):
            alt = base + eps * extra
            for d in range(3):
                assert alt.deriv(d)(1.0) == pytest.approx(base.deriv(d)(1.0), abs=1e-12)
            assert jerk_cost(alt) > j0


def test_quintic_bad_input():
    with pytest.raises(ValueError):
        quintic_boundary(0, 0, 0, 1, 0, 0, 0.0)
    with pytest.raises(ValueError):
        quintic_boundary(float("nan"), 0, 0, 1, 0, 0, 0.3)


# ------------------------------------------------------------------ spline
def _random_spline(rng, n=3):
    knots = np.cumsum(np.r_[rng.uniform(0, 0.1), rng.uniform(0.05, 0.2, n)])
    return PiecewiseQuintic(knots, rng.normal(size=(n, 6)))


def test_eval_derivatives_match_finite_differences():
    rng = np.random.default_rng(3)
    s = _random_spline(rng)
    t = np.linspace(s.t0 + 1e-3, s.t_end - 1e-3, 50)
    h = 1e-6
    for d in range(3):
        fd = (s.eval(t + h, d) - s.eval(t - h, d)) / (2 * h)
        # away from knots only (a random spline is not C¹ across knots)
        away = np.min(np.abs(t[:, None] - s.knots[None]), axis=1) > 2 * h
        np.testing.assert_allclose(fd[away], s.eval(t, d + 1)[away], rtol=1e-4, atol=1e-4)


def test_eval_clamps_and_holds_after_end():
    rng = np.random.default_rng(4)
    s = _random_spline(rng)
    assert s.eval(s.t0 - 5.0) == pytest.approx(s.eval(s.t0))
    end = s.eval(s.t_end)
    assert s.eval(s.t_end + 1.0) == pytest.approx(end)
    assert s.eval(s.t_end + 1.0, 1) == 0.0
    assert s.eval(s.t_end + 1.0, 2) == 0.0
    v = s.eval(np.array([s.t0 - 1, s.t_end + 1]))
    assert v.shape == (2,)


def test_msg_round_trip_in_degrees():
    rng = np.random.default_rng(5)
    s = _random_spline(rng)
    msg = s.to_msg()
    assert isinstance(msg, Spline)
    assert msg.coeffs[0][0] == pytest.approx(math.degrees(s.coeffs[0, 0]))
    wire = msgspec.json.encode(msg)
    back = PiecewiseQuintic.from_msg(msgspec.json.decode(wire, type=Spline))
    t = np.linspace(s.t0, s.t_end, 37)
    np.testing.assert_allclose(back.eval(t), s.eval(t), atol=1e-12)


def test_bad_splines_are_refused():
    with pytest.raises(ValueError):
        PiecewiseQuintic(np.array([0.0, 0.0]), np.zeros((1, 6)))
    with pytest.raises(ValueError):
        PiecewiseQuintic(np.array([0.0, 0.1, 0.2]), np.zeros((1, 6)))
    with pytest.raises(ValueError):
        PiecewiseQuintic(np.array([0.0, 0.1]), np.full((1, 6), np.nan))
    with pytest.raises(ValueError):
        PiecewiseQuintic.from_msg(Spline(knots_s=[0, 0.1], coeffs=[[1, 2, 3]]))


# ------------------------------------------------------------------ min jerk
def test_minjerk_shape_follows_the_thesis():
    mj = MinJerkPlanner()
    Dur = 0.42
    k0, kv0, a0, av0 = D(8), D(150), D(-12), D(100)
    plan = mj.plan(Dur, k0, kv0, a0, av0)
    assert plan.duration_s == Dur
    # start at the measured state
    assert plan.knee.eval(0.0) == pytest.approx(k0)
    assert plan.knee.eval(0.0, 1) == pytest.approx(kv0)
    assert plan.ankle.eval(0.0) == pytest.approx(a0)
    assert plan.ankle.eval(0.0, 1) == pytest.approx(av0)
    # peaks at the via points, at rest
    assert plan.knee.eval(0.25 * Dur) == pytest.approx(D(65))
    assert plan.knee.eval(0.25 * Dur, 1) == pytest.approx(0, abs=1e-9)
    assert plan.ankle.eval(0.5 * Dur) == pytest.approx(D(2))
    # landing
    for s, final in ((plan.knee, D(2)), (plan.ankle, D(-5))):
        assert s.eval(Dur) == pytest.approx(final)
        assert s.eval(Dur, 1) == pytest.approx(0, abs=1e-9)
        assert s.eval(Dur, 2) == pytest.approx(0, abs=1e-7)
    # the peak is the maximum of the swing (no overshoot above 65° from this start)
    t = np.linspace(0, Dur, 400)
    assert plan.knee.eval(t).max() == pytest.approx(D(65), abs=D(0.5))
    # C² at the via point
    tk = 0.25 * Dur
    for d in range(3):
        assert plan.knee.eval(tk - 1e-9, d) == pytest.approx(plan.knee.eval(tk + 1e-9, d), abs=1e-4)


def test_swing_duration_is_sixty_percent_of_stance():
    mj = MinJerkPlanner()
    assert mj.swing_duration(0.65) == pytest.approx(0.39)
    assert mj.swing_duration(None) == MinJerkParams().default_swing_s
    assert mj.swing_duration(10.0) == MinJerkParams().max_swing_s


def test_replan_mid_swing_is_continuous_and_lands():
    mj = MinJerkPlanner()
    Dur = 0.4
    state_k = (D(40), D(-200), D(-500))
    state_a = (D(0), D(20), 0.0)
    for ts in (0.05, 0.15, 0.3, 0.39, 0.45):
        p = mj.replan(ts, Dur, state_k, state_a)
        assert p.knee.t0 == ts
        for d in range(3):
            assert p.knee.eval(ts, d) == pytest.approx(state_k[d])
        assert p.knee.eval(p.knee.t_end) == pytest.approx(D(2))
        assert p.ankle.eval(p.ankle.t_end) == pytest.approx(D(-5))
        assert p.knee.t_end >= max(Dur, ts)
    # before the knee peak, the replan still passes through the peak
    p = mj.replan(0.05, Dur, state_k, state_a)
    assert p.knee.eval(0.1) == pytest.approx(D(65))


def test_knee_hold_keeps_the_peak_then_extends_to_land():
    """minjerk.knee_hold_frac (issue 22): the knee stays at its peak, then extends, still landing at 2° at rest."""
    Dur = 0.4
    mj = MinJerkPlanner(MinJerkParams(knee_hold_frac=0.2))
    p = mj.plan(Dur, D(40), 0.0, D(-10), 0.0)
    hold = np.linspace(0.25 * Dur, 0.45 * Dur, 20)
    assert np.allclose(p.knee.eval(hold), D(65), atol=1e-9)
    assert p.knee.eval(Dur) == pytest.approx(D(2)) and p.knee.eval(Dur, 1) == pytest.approx(0, abs=1e-9)
    # the extension is later than without the hold: more flexion all through it
    p0 = MinJerkPlanner().plan(Dur, D(40), 0.0, D(-10), 0.0)
    t = np.linspace(0.26 * Dur, 0.99 * Dur, 50)
    assert np.all(p.knee.eval(t) > p0.knee.eval(t))
    # a replan inside the hold goes to the peak by the hold's end, then lands
    r = mj.replan(0.12, Dur, (D(60), D(50), 0.0), (D(0), 0.0, 0.0))
    assert r.knee.eval(0.12) == pytest.approx(D(60)) and r.knee.eval(0.45 * Dur) == pytest.approx(D(65))
    assert r.knee.eval(Dur) == pytest.approx(D(2))
    # hold 0 is the thesis' plan exactly
    p00 = MinJerkPlanner(MinJerkParams(knee_hold_frac=0.0)).plan(Dur, D(40), 0.0, D(-10), 0.0)
    assert np.allclose(p00.knee.eval(t), p0.knee.eval(t))


def test_minjerk_bad_input():
    mj = MinJerkPlanner()
    with pytest.raises(ValueError):
        mj.plan(0.0, 0, 0, 0, 0)
    with pytest.raises(ValueError):
        mj.plan(0.4, float("nan"), 0, 0, 0)


# ------------------------------------------------------------------ limiter
def test_limiter_clamps_range_and_velocity():
    lim = CommandLimiter(JointLimits(0.0, D(120), D(600)), JointLimits(D(-30), D(25), D(400)))
    c = lim.apply(D(130), D(100), D(-40), D(-900))
    assert c.knee == pytest.approx(D(120)) and c.knee_vel == 0.0  # no push into the stop
    assert c.ankle == pytest.approx(D(-30)) and c.ankle_vel == 0.0
    assert c.clamped and not c.rejected
    c = lim.apply(D(50), D(900), D(0), D(-900))
    assert c.knee_vel == pytest.approx(D(600)) and c.ankle_vel == pytest.approx(D(-400))
    c = lim.apply(D(50), D(10), D(0), D(-10))
    assert not c.clamped and c.knee == pytest.approx(D(50))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_limiter_rejects_non_finite_and_holds_last(bad):
    lim = CommandLimiter()
    lim.apply(D(30), D(50), D(2), D(0))
    for i in range(4):
        args = [D(31), D(50), D(2), D(0)]
        args[i] = bad
        c = lim.apply(*args)
        assert c.rejected
        assert c.knee == pytest.approx(D(30)) and c.ankle == pytest.approx(D(2))
        assert c.knee_vel == 0.0 and c.ankle_vel == 0.0
        assert all(math.isfinite(x) for x in c[:4])
    assert lim.n_rejected == 4
    # first command ever rejected → the reset hold pose
    lim2 = CommandLimiter(hold=(D(5), D(-3)))
    c = lim2.apply(float("nan"), 0, 0, 0)
    assert c.knee == pytest.approx(D(5)) and c.ankle == pytest.approx(D(-3))


def test_limiter_slew_limits_set_point_steps():
    lim = CommandLimiter()
    lim.apply(D(10), 0, 0, 0, t=0.0)
    c = lim.apply(D(60), 0, 0, 0, t=0.001)
    assert c.knee == pytest.approx(D(10) + D(600) * 0.001)
    assert c.clamped


def test_limiter_degrees_interface():
    lim = CommandLimiter.from_config({"planner.limits.knee_max_deg": 90.0})
    c = lim.apply_deg(100.0, 0.0, 0.0, 0.0)
    assert c.knee == pytest.approx(90.0)
