"""The bounded forecast wait (issue 23): a reactive cycle waits for its own tick's forecast for at most
``planner.forecast_wait_ms`` of wall clock, then plans on the newest forecast there is and says so."""
import math

import pytest

from schemas.messages import GaitEvent, Joints, PlanTrajectory
from services.common.config import Config
from services.planning.scenarios import TOE_OFF_ANKLE, TOE_OFF_KNEE
from services.planning.session import PlanningSession
from tests.planning.test_node import SW, T0, _forecast


def _session(cfg=None):
    s = PlanningSession(Config(cfg or {}))
    s.event(GaitEvent(t=T0 - 0.65, kind="heel_strike", swing=0, controller="minjerk"))
    s.joints(Joints(t=T0, knee_deg=math.degrees(TOE_OFF_KNEE), knee_vel_dps=250.0,
                    ankle_deg=math.degrees(TOE_OFF_ANKLE), ankle_vel_dps=60.0))
    s.event(GaitEvent(t=T0, kind="toe_off", swing=1, controller="reactive"))
    for i in range(0, 21):
        s.pose(T0 + i / 1000, math.degrees(SW.thigh[i]), float(SW.hip[i]))
    return s


def test_the_wait_is_bounded_and_the_plan_says_it_used_an_older_forecast():
    s = _session({"planner.forecast_wait_ms": 4.0})
    t1 = T0 + 0.010
    assert s.clock(t1, now=100.0) == [] and s.wake_at() == pytest.approx(100.004)
    out = s.forecast(_forecast(t1, 10))                       # in time: its own tick's forecast
    assert out.forecast_age_s == 0.0 and s.wake_at() is None
    t2 = T0 + 0.020
    assert s.clock(t2, now=200.0) == []
    assert s.expire(200.003) is None                          # not yet
    late = s.expire(200.004)                                  # the bound: plan on the newest (t1's) forecast
    assert late is not None and late.t == t2 and late.status in ("ok", "soft", "reused")
    assert late.forecast_age_s == pytest.approx(0.010)
    assert s.waits_timed_out == 1 and s.pending_t is None and s.wake_at() is None
    assert s.forecast(_forecast(t2, 20)) is None              # its forecast, too late now: no second plan
    msg = PlanTrajectory(t=late.t, swing=1, controller="reactive", status=late.status, knee=late.knee.to_msg(),
                         ankle=late.ankle.to_msg(), solve_ms=late.solve_ms, forecast_age_s=late.forecast_age_s)
    assert msg.forecast_age_s == pytest.approx(0.010)


def test_zero_means_the_next_pose_batch_ends_the_wait():
    s = _session({"planner.forecast_wait_ms": 0.0})
    assert s.clock(T0 + 0.010, now=100.0) == [] and s.wake_at() is None
    assert s.expire(1e9) is None
    late = s.clock(T0 + 0.020, now=100.010)
    assert [o.t for o in late] == [T0 + 0.010] and s.waited_out == 1 and s.waits_timed_out == 0


def test_a_bad_wait_is_refused_in_one_line():
    with pytest.raises(ValueError, match="planner.forecast_wait_ms"):
        Config({"planner.forecast_wait_ms": 50.0})
