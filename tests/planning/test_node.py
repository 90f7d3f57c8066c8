"""PlanningNode in batch (LocalBus): per-swing controller, 100 Hz in rig time, staleness fallback."""
import math

import numpy as np
import pytest

from schemas.messages import EstimateBatch, EstimateLeg, GaitEvent, Joints, PredictHip, SensorBatch, SensorFrame
from services.common.batcher import Batcher
from services.common.config import Config
from services.common.lockstep import LocalBus
from services.planning.node import PlanningNode
from services.planning.scenarios import TOE_OFF_ANKLE, TOE_OFF_KNEE, synthetic_swing
from services.planning.spline import PiecewiseQuintic

SW = synthetic_swing(0.05)
T0 = 20.0


def _est(t, i, j: Joints | None = None):
    z3 = [0.0, 0.0, 0.0]
    enc = {} if j is None else dict(knee_deg=j.knee_deg, knee_vel_dps=j.knee_vel_dps, ankle_deg=j.ankle_deg,
                                    ankle_vel_dps=j.ankle_vel_dps)
    return EstimateLeg(t=t, q=[1.0, 0, 0, 0], p=z3, v=z3, hip=z3, knee=z3, ankle=z3, heel=z3, toe=z3,
                       thigh_angle_deg=math.degrees(SW.thigh[i]), hip_height_m=float(SW.hip[i]), cov_diag=[0.0] * 10,
                       **enc)


def _frame(j: Joints) -> SensorFrame:
    return SensorFrame(t=j.t, gyro=[0.0] * 3, accel=[0.0, 0.0, 9.81], range_m=0.0, lidar_valid=False,
                       knee_deg=j.knee_deg, knee_vel_dps=j.knee_vel_dps, ankle_deg=j.ankle_deg,
                       ankle_vel_dps=j.ankle_vel_dps, force_n=[0.0] * 3)


def _forecast(t, i, swing=1, nan=False):
    idx = np.arange(i, SW.t.size, 10)
    hip = SW.hip[idx].copy()
    if nan:
        hip[2] = np.nan
    return PredictHip(t=t, swing_time=float(SW.t[i]), horizon_s=SW.t[idx].tolist(),
                      thigh_angle_deg=np.degrees(SW.thigh[idx]).tolist(), thigh_angle_std=[1.0] * idx.size,
                      hip_height_m=hip.tolist(), hip_height_std=[0.01] * idx.size, swing=swing)


def _run(controller, n_ms=300, pose_gap=(None, None), forecast_nan=False, cfg=None):
    """A swing as the live lab sends it: the encoders (in ``sensors/batch``) and the poses (in
    ``estimate/batch``) in 10-sample batches on the 10 ms grid, flushed before the toe-off event."""
    out = []
    bus = LocalBus(on_message=lambda k, m: out.append((k, m)))
    node = PlanningNode(bus, cfg or Config(), strict=True)
    node.setup()
    ev = bus.publisher("gait/events")
    sensors = Batcher(bus.publisher("sensors/batch"), lambda t, fs: SensorBatch(t=t, frames=fs))
    poses = Batcher(bus.publisher("estimate/batch"), lambda t, ss: EstimateBatch(t=t, samples=ss))
    ev.put(GaitEvent(t=T0 - 0.65, kind="heel_strike", swing=0, controller="minjerk"))
    j = Joints(t=T0, knee_deg=math.degrees(TOE_OFF_KNEE), knee_vel_dps=250.0,
               ankle_deg=math.degrees(TOE_OFF_ANKLE), ankle_vel_dps=60.0)
    sensors.add(_frame(j))
    poses.add(_est(T0, 0, j))
    sensors.flush()
    poses.flush()
    ev.put(GaitEvent(t=T0, kind="toe_off", swing=1, controller=controller))
    bus.drain()
    plan = None
    for i in range(1, n_ms):
        t = T0 + i / 1000
        # the joints follow the newest plan, as the rig would
        if plan is not None:
            st = t - T0
            k = PiecewiseQuintic.from_msg(plan.knee)
            a = PiecewiseQuintic.from_msg(plan.ankle)
            j = Joints(t=t, knee_deg=math.degrees(k.eval(st)), knee_vel_dps=math.degrees(k.eval(st, 1)),
                       ankle_deg=math.degrees(a.eval(st)), ankle_vel_dps=math.degrees(a.eval(st, 1)))
        else:
            j = Joints(t=t, knee_deg=j.knee_deg, knee_vel_dps=j.knee_vel_dps, ankle_deg=j.ankle_deg,
                       ankle_vel_dps=j.ankle_vel_dps)
        sensors.add(_frame(j))
        gap = pose_gap[0] is not None and pose_gap[0] <= i < pose_gap[1]
        if not gap:
            poses.add(_est(t, i, j))
        elif i % 10 == 0:
            poses.items.clear()           # the estimator is silent: nothing of this period goes out
        if i % 10 == 5:
            bus.publisher("predict/hip").put(_forecast(t, i, nan=forecast_nan))
        bus.drain()
        plans = [m for k, m in out if k.endswith("plan/trajectory")]
        plan = plans[-1] if plans else None
    return node, [m for k, m in out if k.endswith("plan/trajectory")], [m for k, m in out if k.endswith("plan/bounds")]


def test_minjerk_swing_publishes_the_baseline_at_toe_off_and_at_100_hz():
    node, plans, bounds = _run("minjerk", n_ms=200)
    assert plans[0].t == T0 and plans[0].status == "minjerk" and plans[0].swing == 1
    assert all(p.status == "minjerk" for p in plans)
    dts = np.diff([p.t for p in plans])
    assert np.allclose(dts, 0.010, atol=1.5e-3)
    assert plans[0].knee == plans[-1].knee        # the same baseline, re-published
    k = PiecewiseQuintic.from_msg(plans[0].knee)
    assert k.eval(0.25 * plans[0].swing_duration_s) == pytest.approx(math.radians(65.0))
    assert plans[0].swing_duration_s == pytest.approx(0.6 * 0.65)
    assert not bounds


def test_reactive_swing_plans_at_100_hz_with_bounds():
    node, plans, bounds = _run("reactive", n_ms=160)
    reactive = [p for p in plans if p.status in ("ok", "soft")]
    assert len(reactive) >= 12
    assert all(p.controller == "reactive" and p.mode == "alternating" for p in reactive)
    assert bounds and len(bounds[-1].sample_s) == node.cfg["planner.n_samples"]
    for p in reactive:
        for s in (p.knee, p.ankle):
            assert np.all(np.isfinite(np.asarray(s.coeffs)))
            assert s.knots_s[0] == pytest.approx(p.swing_time)
    c = node.counters()
    assert c["plans"] == len(plans) and c["cycle_p99_ms"] > 0


def test_stale_pose_falls_back_to_minimum_jerk_and_recovers():
    node, plans, _ = _run("reactive", n_ms=150, pose_gap=(60, 100))
    st = [(round(p.t - T0, 3), p.status) for p in plans]
    stale = [s for s in st if s[1] == "stale_pose"]
    assert stale, st
    # the last pose before the gap is at 59 ms: stale once it is more than 20 ms old (cycle at 80 ms)
    assert min(s[0] for s in stale) == pytest.approx(0.080)
    assert not any(s[1] == "stale_pose" for s in st if s[0] < 0.079)
    assert max(s[0] for s in stale) < 0.110
    assert any(s[1] in ("ok", "soft") and s[0] > 0.110 for s in st)   # fresh again: reactive again
    assert node.counters()["stale_pose"] == len(stale)
    assert node.session.fallbacks >= 1
    # the fallback starts from the measured state, so the command does not jump
    first = next(p for p in plans if p.status == "stale_pose")
    prev = plans[plans.index(first) - 1]
    a = PiecewiseQuintic.from_msg(prev.knee).eval(first.swing_time)
    b = PiecewiseQuintic.from_msg(first.knee).eval(first.swing_time)
    assert abs(math.degrees(a - b)) < 3.0


def test_stale_pose_sets_fallback_state():
    bus = LocalBus()
    node = PlanningNode(bus, Config(), strict=True)
    node.setup()
    bus.publisher("gait/events").put(GaitEvent(t=1.0, kind="toe_off", swing=3, controller="reactive"))
    bus.publisher("estimate/batch").put(EstimateBatch(t=1.0, samples=[_est(1.0, 0)]))
    # the estimator falls silent; the encoders' batches keep the planner's clock
    sensors = Batcher(bus.publisher("sensors/batch"), lambda t, fs: SensorBatch(t=t, frames=fs))
    for i in range(1, 40):
        sensors.add(_frame(Joints(t=1.0 + i / 1000, knee_deg=40.0, knee_vel_dps=0.0, ankle_deg=-10.0,
                                  ankle_vel_dps=0.0)))
    bus.drain()
    assert node.state == "fallback" and "old" in node.state_why


def test_nan_forecast_gives_fallback_not_nan():
    node, plans, _ = _run("reactive", n_ms=120, forecast_nan=True)
    assert {p.status for p in plans[1:]} == {"fallback_minjerk"}
    assert node.session.planner_errors >= 1
    for p in plans:
        assert np.all(np.isfinite(np.asarray(p.knee.coeffs)))


def test_truth_pose_source_is_opt_in():
    cfg = Config({"planner.pose_source": "truth"})
    bus = LocalBus()
    node = PlanningNode(bus, cfg, strict=True)
    node.setup()
    bus.publisher("estimate/batch").put(EstimateBatch(t=1.0, samples=[_est(1.0, 0)]))
    bus.drain()
    assert node.session.pose_t == -math.inf       # the estimates are not listened to in truth mode


def test_live_mode_change_keeps_the_swing_and_counters():
    bus = LocalBus()
    node = PlanningNode(bus, Config(), strict=True)
    node.setup()
    node.planner.start_swing(0.4, (0.6, 4.0, 0.0), (-0.2, 1.0, 0.0))
    node.planner.qp_failures = 3
    ref = node.planner.reference
    node.cfg.set("planner.mode", "joint")
    node.on_params({"planner.mode": "joint"})
    assert node.planner.p.mode == "joint"
    assert node.planner.qp_failures == 3 and node.planner.reference is ref


@pytest.mark.parametrize("rule", ["stance_fraction", "recent_swings"])
def test_reactive_swing_duration_rule(rule):
    bus = LocalBus()
    node = PlanningNode(bus, Config({"planner.swing_duration": rule}), strict=True)
    node.setup()
    ev = bus.publisher("gait/events")
    t = 0.0
    for k, (stance, swing, landing) in enumerate([(0.7, 0.42, "heel_strike"), (0.7, 0.40, "heel_strike"),
                                                  (0.7, 0.20, "toe_strike"), (0.9, 0.41, "heel_strike")]):
        ev.put(GaitEvent(t=t, kind="toe_off", swing=k, controller="minjerk"))
        t += swing
        ev.put(GaitEvent(t=t, kind=landing, swing=k, controller="minjerk"))
        t += stance
    ev.put(GaitEvent(t=t, kind="toe_off", swing=9, controller="reactive"))
    bus.drain()
    if rule == "stance_fraction":
        assert node.session.duration == pytest.approx(0.6 * 0.9)
    else:
        assert node.session.duration == pytest.approx(0.41)      # median of 0.42, 0.40, 0.41; the toe strike is left out
    ev.put(GaitEvent(t=t + 0.4, kind="heel_strike", swing=9, controller="reactive"))
    ev.put(GaitEvent(t=t + 1.3, kind="toe_off", swing=10, controller="minjerk"))
    bus.drain()
    assert node.session.duration == pytest.approx(0.6 * 0.9)     # the baseline keeps the thesis rule


def test_a_reactive_cycle_waits_for_its_ticks_forecast():
    """planner.await_forecast: the plan of tick t uses the forecast conditioned on the pose of t; a forecast
    that does not come in time is waited for one pose batch, then the cycle runs on what there is."""
    from services.planning.session import PlanningSession

    s = PlanningSession(Config())
    s.event(GaitEvent(t=T0 - 0.65, kind="heel_strike", swing=0, controller="minjerk"))
    s.joints(Joints(t=T0, knee_deg=math.degrees(TOE_OFF_KNEE), knee_vel_dps=250.0,
                    ankle_deg=math.degrees(TOE_OFF_ANKLE), ankle_vel_dps=60.0))
    assert s.event(GaitEvent(t=T0, kind="toe_off", swing=1, controller="reactive")).status == "minjerk"
    for i in range(0, 11):
        s.pose(T0 + i / 1000, math.degrees(SW.thigh[i]), float(SW.hip[i]))
    t1 = T0 + 0.010
    assert s.clock(t1) == []                          # waiting: no forecast of this tick yet
    assert s.forecast(_forecast(T0 + 0.005, 5)) is None   # an older forecast does not end the wait
    out = s.forecast(_forecast(t1, 10))
    assert out is not None and out.t == t1 and out.status in ("ok", "soft", "reused")   # not a fallback
    for i in range(11, 21):
        s.pose(T0 + i / 1000, math.degrees(SW.thigh[i]), float(SW.hip[i]))
    assert s.clock(T0 + 0.020) == []                  # waits again ...
    for i in range(21, 31):
        s.pose(T0 + i / 1000, math.degrees(SW.thigh[i]), float(SW.hip[i]))
    late = s.clock(T0 + 0.030)                        # ... its forecast never came: it runs now, on the last one
    assert [o.t for o in late] == [T0 + 0.020] and late[0].status in ("ok", "soft", "reused")
    assert s.waited_out == 1 and s.pending_t == T0 + 0.030
    # off: the cycle runs at once, on the forecast there is
    c = Config({"planner.await_forecast": False})
    s2 = PlanningSession(c)
    s2.event(GaitEvent(t=T0, kind="toe_off", swing=1, controller="reactive"))
    s2.pose(t1, math.degrees(SW.thigh[10]), float(SW.hip[10]))
    assert [o.status for o in s2.clock(t1)] == ["fallback_minjerk"]     # no forecast yet
