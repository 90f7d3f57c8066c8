"""The planner's closed-loop robustness options: plan continuity, hip persistence, heel-first, clip_intervals."""
import math

import numpy as np
import pytest

from services.common.leg_model import point_height
from services.planning.ik_bounds import clip_intervals
from services.planning.planner import PlannerParams, SwingPlanner
from services.planning.scenarios import (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, TOE_OFF_KNEE, TOE_OFF_KNEE_VEL,
                                         synthetic_swing)

D = math.radians
NAN = np.nan


def _start(sp, sw):
    sp.reset()
    sp.start_swing(sw.duration_s, (TOE_OFF_KNEE, TOE_OFF_KNEE_VEL, 0.0), (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, 0.0))


def _fc(sw, i, hip=None):
    ft = sw.t[i::10]
    h = (sw.hip if hip is None else hip)[i::10]
    return ft, sw.thigh[i::10], np.full(ft.size, D(1)), h, np.full(ft.size, 0.003)


# ------------------------------------------------------------------ clip_intervals
def test_clip_intervals_drops_emptied_intervals_and_compacts_left():
    lo = np.array([[0.0, 2.0, 4.0], [0.0, NAN, NAN], [1.0, 3.0, NAN]])
    hi = np.array([[1.0, 3.0, 5.0], [1.0, NAN, NAN], [2.0, 4.0, NAN]])
    L, H = clip_intervals(lo, hi, np.array([2.5, -np.inf, 5.0]), np.array([np.inf, 0.5, np.inf]))
    np.testing.assert_allclose(L[0, :2], [2.5, 4.0])
    np.testing.assert_allclose(H[0, :2], [3.0, 5.0])
    assert L[1, 0] == 0.0 and H[1, 0] == 0.5
    assert np.isnan(L[2]).all()                  # both intervals lie below the floor
    assert L.shape[1] == 2                       # no sample keeps 3 intervals
    assert np.isnan(L[0, 2:]).all() if L.shape[1] > 2 else True


# ------------------------------------------------------------------ initial state
@pytest.mark.parametrize("mode", ["alternating", "joint"])
def test_initial_state_plan_continues_the_command_not_the_lagging_joint(mode):
    sw = synthetic_swing(0.0)
    i = 60
    t = sw.t[i]
    for initial, expect_cmd in (("plan", True), ("measured", False)):
        sp = SwingPlanner(params=PlannerParams(mode=mode, initial_state=initial))
        _start(sp, sw)
        cmd = sp.knee.state(t)
        lag = (cmd[0] - D(6), cmd[1] - D(80))     # a PD drive behind its command
        r = sp.plan(t, sw.duration_s, lag, (sp.ankle.eval(t), sp.ankle.eval(t, 1)), *_fc(sw, i))
        start = r.knee.eval(t)
        if expect_cmd:
            assert start == pytest.approx(cmd[0], abs=1e-9)
            assert r.knee.eval(t, 1) == pytest.approx(cmd[1], abs=1e-7)
        else:
            assert start == pytest.approx(lag[0], abs=1e-9)


def test_initial_state_plan_reseeds_from_the_encoders_beyond_the_threshold():
    sw = synthetic_swing(0.0)
    i = 60
    t = sw.t[i]
    sp = SwingPlanner(params=PlannerParams(initial_state="plan", reseed=D(10)))
    _start(sp, sw)
    cmd = sp.knee.state(t)
    far = (cmd[0] - D(20), 0.0)                   # knocked 20° off its command
    r = sp.plan(t, sw.duration_s, far, (sp.ankle.eval(t), sp.ankle.eval(t, 1)), *_fc(sw, i))
    assert r.knee.eval(t) == pytest.approx(far[0], abs=1e-9)


# ------------------------------------------------------------------ hip persistence
def _clearance_planned(r, sw, t0, hip_truth):
    ts = r.sample_s
    k, a = r.knee.eval(ts), r.ankle.eval(ts)
    th = np.interp(ts, sw.t, sw.thigh)
    z = np.interp(ts, sw.t, hip_truth)
    return np.minimum(point_height(SwingPlanner().leg, th, z, k, a, "toe"),
                      point_height(SwingPlanner().leg, th, z, k, a, "heel"))


def test_hip_persistence_plans_against_a_drop_the_forecast_reverts():
    sw = synthetic_swing(0.0)
    i = 150                                       # mid-swing, where toe clearance is least
    t = sw.t[i]
    drop = 0.03
    low = sw.hip - drop * (sw.t >= t - 0.03)      # the hip is 3 cm down now and stays down
    # a forecast that starts at the measured (low) height and reverts to normal within 60 ms
    revert = sw.hip - drop * np.clip(1 - (sw.t - t) / 0.06, 0, 1) * (sw.t >= t - 0.03)
    results = {}
    for on in (False, True):
        sp = SwingPlanner(params=PlannerParams(hip_persistence=on, heel_first_frac=0.0))
        _start(sp, sw)
        ft, th, sth, zh, szh = _fc(sw, i, revert)
        r = sp.plan(t, sw.duration_s, sp.knee.state(t)[:2], sp.ankle.state(t)[:2], ft, th, sth, zh, szh,
                    height_prior=sw.hip[i::10])
        results[on] = _clearance_planned(r, sw, t, low)[r.knee_bounds.bounds.ground].min()
    assert results[True] > results[False] + 0.005       # persistence keeps the foot higher …
    assert results[True] >= -1e-3                       # … and clear of the ground that is really there


def test_hip_persistence_ignores_a_hip_above_its_prior_and_checks_input():
    sw = synthetic_swing(0.0)
    i = 150
    t = sw.t[i]
    sp = SwingPlanner()
    _start(sp, sw)
    args = (t, sw.duration_s, sp.knee.state(t)[:2], sp.ankle.state(t)[:2])
    r0 = sp.plan(*args, *_fc(sw, i))
    _start(sp, sw)
    r1 = sp.plan(*args, *_fc(sw, i), height_prior=sw.hip[i::10] - 0.02)   # the hip is 2 cm above prior
    ts = r0.sample_s
    np.testing.assert_allclose(r0.knee.eval(ts), r1.knee.eval(ts), atol=1e-9)
    _start(sp, sw)
    with pytest.raises(ValueError, match="height_prior"):
        sp.plan(*args, *_fc(sw, i), height_prior=np.full(3, 0.9))


def test_drop_extrapolation_lifts_the_foot_only_for_a_falling_hip():
    sw = synthetic_swing(0.0)
    i = 150
    t = sw.t[i]
    out = {}
    for rate in (None, -0.5, +0.5):
        sp = SwingPlanner(params=PlannerParams(heel_first_frac=0.0))
        _start(sp, sw)
        r = sp.plan(t, sw.duration_s, sp.knee.state(t)[:2], sp.ankle.state(t)[:2], *_fc(sw, i),
                    height_prior=sw.hip[i::10], height_rate=rate)
        ground = r.knee_bounds.bounds.ground
        out[rate] = _clearance_planned(r, sw, t, sw.hip)[ground].min()   # against the forecast hip
    assert out[-0.5] > out[None] + 0.005          # a falling hip: more clearance planned
    assert out[+0.5] == pytest.approx(out[None], abs=1e-9)


# ------------------------------------------------------------------ heel first
@pytest.mark.parametrize("mode", ["alternating", "joint"])
def test_heel_first_keeps_the_toe_up_late_in_swing(mode):
    sw = synthetic_swing(0.0)
    i = 200
    t = sw.t[i]
    pitch_min = {}
    for frac in (0.0, 0.5):
        sp = SwingPlanner(params=PlannerParams(mode=mode, heel_first_frac=frac, heel_first_pitch=D(5)))
        _start(sp, sw)
        # a knee still well flexed late in swing: without the constraint the toe points down
        ks = (D(55), 0.0)
        sp.knee = type(sp.knee).through_states([sw.t[0], t, sw.duration_s],
                                               [(TOE_OFF_KNEE, 0, 0), (D(55), 0, 0), (D(2), 0, 0)])
        r = sp.plan(t, sw.duration_s, ks, sp.ankle.state(t)[:2], *_fc(sw, i))
        ts = r.sample_s
        hf = ts >= frac * sw.duration_s
        pitch = np.interp(ts, sw.t, sw.thigh) - r.knee.eval(ts) + r.ankle.eval(ts)
        pitch_min[frac] = pitch[hf].min()
        if frac > 0 and r.status == "ok":
            assert pitch[hf].min() >= D(5) - 1e-6
    assert pitch_min[0.5] > pitch_min[0.0]
