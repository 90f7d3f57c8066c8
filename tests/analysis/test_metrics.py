"""Every outcome metric on constructed sessions whose answer is known by construction."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.analysis import metrics
from services.analysis.session import Session
from services.common import mcap_io
from services.common.config import Config
from services.common.leg_model import LegModel
from tests.analysis.synth import SwingSpec, build

S = SwingSpec


def truth_specs():
    return [
        S("minjerk", hip_h=0.85, thigh_deg=0, toe_z=0.02, landing_knee_deg=30, grf_n=10, trips=["scuff"], plan_knee_deg=0),
        S("minjerk", hip_h=0.95, thigh_deg=10, toe_z=0.06, landing_knee_deg=2, grf_n=0, plan_knee_deg=60),
        S("minjerk", hip_h=0.90, thigh_deg=0, toe_z=0.04, landing_knee_deg=40, grf_n=5, trips=["scuff", "toe_strike"],
          plan_knee_deg=0),
        S("reactive", hip_h=0.85, thigh_deg=0, toe_z=0.05, landing_knee_deg=2, decoy_knee_deg=0, plan_knee_deg=60,
          minjerk_ref_knee_deg=0),
        S("reactive", hip_h=0.95, thigh_deg=10, toe_z=0.055, landing_knee_deg=25, trips=["toe_strike"], plan_knee_deg=60,
          minjerk_ref_knee_deg=60),
        S("reactive", hip_h=0.90, thigh_deg=10, toe_z=0.052, landing_knee_deg=2, plan_knee_deg=60,
          solve_ms=[1, 2, 3, 4, 5]),
    ]


@pytest.fixture(scope="module")
def cfg():
    return Config()


@pytest.fixture(scope="module")
def truth_session():
    return Session.from_messages(build(truth_specs(), qp_failures_status=5), name="truth")


def test_construction_premises():
    """The counterfactual answers below rest on these kinematic facts."""
    lm = LegModel()
    low = lambda th, h, k, a=0.0: min(lm.planar(math.radians(th), h, math.radians(k), math.radians(a))[p][2]  # noqa: E731
                                      for p in ("toe", "heel"))
    assert low(0, 0.85, 0) < -0.05 and low(0, 0.90, 0) < -0.02       # straight leg, low hip: in the ground
    for th, h in [(0, 0.85), (10, 0.95), (10, 0.90)]:
        assert low(th, h, 60) > 0.005                                  # flexed knee: clear


def test_swings_trips_and_rates(truth_session, cfg):
    doc = metrics.analyze([truth_session], cfg, estimation=False)
    mj, re = doc["minjerk"], doc["reactive"]
    assert (mj["swings"], mj["trips"], re["swings"], re["trips"]) == (3, 2, 3, 1)
    assert mj["trip_rate"] == pytest.approx(2 / 3) and re["trip_rate"] == pytest.approx(1 / 3)
    assert (mj["scuffs"], mj["toe_strikes"], re["scuffs"], re["toe_strikes"]) == (2, 1, 0, 1)
    assert doc["trip_reduction"] == pytest.approx(0.5)
    assert doc["trip_source"] == "truth/trips"


def test_landing_knee(truth_session, cfg):
    doc = metrics.analyze([truth_session], cfg, estimation=False)
    assert doc["minjerk"]["landing_knee_deg"] == {"median": 30.0, "p90": pytest.approx(38.0), "n": 3}
    assert doc["reactive"]["landing_knee_deg"]["median"] == 2.0
    assert doc["reactive"]["landing_knee_deg"]["p90"] == pytest.approx(2 + 0.8 * 23)


def test_swing_grf_integral(truth_session, cfg):
    """|F| = g during the 400 samples of swing ⇒ ∫ = g · 0.399 s (trapezoid, [toe-off, strike))."""
    sw = metrics.swing_records([truth_session], cfg)
    assert [w.grf_integral_ns for w in sw[:3]] == pytest.approx([3.99, 0.0, 1.995])
    doc = metrics.analyze([truth_session], cfg, estimation=False)
    assert doc["minjerk"]["swing_grf_integral_ns"]["median"] == pytest.approx(1.995)
    # from the truth instead of the load cell: the same here
    c2 = cfg.copy()
    c2.set("analysis.grf_source", "truth")
    assert [w.grf_integral_ns for w in metrics.swing_records([truth_session], c2)[:3]] == pytest.approx([3.99, 0, 1.995])


def test_toe_vs_hip_slope(truth_session, cfg):
    doc = metrics.analyze([truth_session], cfg, estimation=False)
    assert doc["minjerk"]["toe_vs_hip_height_slope"] == pytest.approx(0.4)
    assert doc["reactive"]["toe_vs_hip_height_slope"] == pytest.approx(0.05)
    assert metrics.slope([1, 1, 1], [1, 2, 3]) is None and metrics.slope([1, 2], [1, 2]) is None


def test_counterfactual(truth_session, cfg):
    sw = metrics.swing_records([truth_session], cfg)
    assert [w.cf_contact for w in sw] == [True, False, True, False, False, False]
    # the reactive swing 3 starts with a straight-knee decoy plan, replaced before the checked window:
    # only the newest plan counts
    assert sw[3].cf_clearance_m > 0.005
    assert [w.cf_minjerk_contact for w in sw[3:]] == [True, False, None]
    doc = metrics.analyze([truth_session], cfg, estimation=False)
    assert doc["minjerk"]["counterfactual_trip_rate"] == pytest.approx(2 / 3)
    assert doc["reactive"]["counterfactual_trip_rate"] == 0.0
    assert doc["reactive"]["counterfactual_minjerk_trip_rate"] == pytest.approx(0.5)
    assert doc["counterfactual_reduction"] == pytest.approx(1.0)


def test_counterfactual_window_excludes_landing(cfg):
    """A plan that reaches into the ground only in the landing phase is not a contact."""
    from schemas import messages as m
    from services.planning.spline import PiecewiseQuintic

    msgs = build([S("minjerk", hip_h=0.85, thigh_deg=0, plan_knee_deg=60)])
    t0 = next(x[2].t for x in msgs if x[1] == "gait/events")
    # knee 60° until 90% of swing, then straight: the foot goes into the ground only after cf_end_frac
    knee = PiecewiseQuintic([0.0, 0.36, 0.4], np.radians([[60, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]])).to_msg()
    flat = PiecewiseQuintic.constant(0.0, 0.0, 0.4).to_msg()
    msgs = [x for x in msgs if x[1] != "plan/trajectory"]
    msgs.append(("sim0", "plan/trajectory", m.PlanTrajectory(t=t0, swing=0, controller="minjerk", status="minjerk",
                                                             knee=knee, ankle=flat, solve_ms=0.1), int(t0 * 1e9)))
    s = Session.from_messages(msgs)
    assert metrics.swing_records([s], cfg)[0].cf_contact is False
    c2 = cfg.copy()
    c2.set("analysis.cf_end_frac", 1.0)
    assert metrics.swing_records([s], c2)[0].cf_contact is True


def test_planner_stats(truth_session):
    ps = metrics.planner_stats([truth_session])
    # reactive plans' solve_ms: 0.5 ×3 (swings 3 and 4) and 1..5 (swing 5)
    assert ps["cycle_ms_p50"] == pytest.approx(1.5)
    assert ps["cycle_ms_p99"] == pytest.approx(4 + 0.93)
    assert ps["qp_failures"] == 5 and ps["fallbacks"] == 1
    assert ps["statuses"] == {"minjerk": 3, "ok": 8}


def test_classification_without_truth(cfg):
    specs = [S("minjerk", grf_n=20, landing_knee_deg=2), S("minjerk", landing_knee_deg=30),
             S("reactive", landing_knee_deg=2, end_kind="toe_strike"), S("reactive", grf_n=2, landing_knee_deg=10)]
    s = Session.from_messages(build(specs, truth=False))
    doc = metrics.analyze([s], cfg)
    assert (doc["minjerk"]["trips"], doc["reactive"]["trips"]) == (2, 1)
    assert (doc["minjerk"]["scuffs"], doc["minjerk"]["toe_strikes"]) == (1, 1)
    assert doc["trip_source"].startswith("load cell")
    assert doc["minjerk"]["landing_knee_deg"]["median"] == pytest.approx(16.0)  # from the encoders
    assert doc["minjerk"]["counterfactual_trip_rate"] is None                    # needs truth
    assert doc["estimation"]["heel_toe_rmse_mm"] is None and doc["estimation"]["note"]
    # thresholds are configuration
    c2 = cfg.copy()
    c2.set("analysis.scuff_grf_integral_ns", 10.0)
    c2.set("analysis.toe_strike_knee_deg", 5.0)
    doc2 = metrics.analyze([s], c2, estimation=False)
    assert (doc2["minjerk"]["trips"], doc2["reactive"]["trips"]) == (1, 2)


def test_swings_without_gait_events(cfg):
    msgs = [x for x in build(truth_specs()) if x[1] != "gait/events"]
    s = Session.from_messages(msgs)
    sw = metrics.find_swings(s)
    assert [w.controller for w in sw] == ["minjerk"] * 3 + ["reactive"] * 3
    assert all(w.duration == pytest.approx(0.4) for w in sw)
    doc = metrics.analyze([s], cfg, estimation=False)
    assert (doc["minjerk"]["trips"], doc["reactive"]["trips"]) == (2, 1)


def test_sessions_aggregate(truth_session, cfg):
    doc = metrics.analyze([truth_session, truth_session], cfg, estimation=False)
    assert (doc["minjerk"]["swings"], doc["minjerk"]["trips"]) == (6, 4)
    assert doc["trip_reduction"] == pytest.approx(0.5)
    assert [x["swings"] for x in doc["sessions"]] == [6, 6]


def test_empty_session(cfg):
    doc = metrics.analyze([Session()], cfg)
    assert doc["minjerk"]["swings"] == 0 and doc["minjerk"]["trip_rate"] is None
    assert doc["trip_reduction"] is None and doc["planner"]["cycle_ms_p50"] is None


def test_same_answer_through_an_mcap_file(tmp_path, truth_session, cfg):
    msgs = build(truth_specs(), qp_failures_status=5)
    p = tmp_path / "s.mcap"
    with mcap_io.McapWriter(p, metadata={"session": {"trip_elicitation": "true"}}) as w:
        for rig, topic, msg, lt in msgs:
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)
    s = Session.load(p)
    assert s.elicitation is True and s.rig == "sim0"
    a = metrics.analyze([s], cfg, estimation=False)
    b = metrics.analyze([truth_session], cfg, estimation=False)
    a.pop("sessions"), b.pop("sessions")
    assert a == b


def test_desired_angles_follow_the_newest_plan_in_swing_time():
    from schemas import messages as m
    from services.planning.spline import PiecewiseQuintic

    ramp = PiecewiseQuintic(np.array([0.0, 0.4]), np.radians([[0, 40, 0, 0, 0, 0]]))   # 0→40° over the swing
    flat = PiecewiseQuintic.constant(math.radians(7.0), 0.0, 0.4)
    t0 = 10.0

    def plan(t, spl, swing_time):
        return m.PlanTrajectory(t=t, swing=0, controller="reactive", status="ok", knee=spl.to_msg(),
                                ankle=flat.to_msg(), solve_ms=0.1, swing_time=swing_time)

    t = np.array([10.05, 10.1, 10.2, 10.3])
    for st in (0.0, 0.1):   # the second plan states its swing time, or leaves it at 0 (the gait event is used)
        plans = [plan(t0, flat, 0.0), plan(t0 + 0.1, ramp, st)]
        k, a = metrics.desired_joint_angles(plans, t, t0)
        assert np.degrees(k) == pytest.approx([7.0, 10.0, 20.0, 30.0])
        assert np.degrees(a) == pytest.approx([7.0] * 4)


def test_counterfactual_toe_first_landing(cfg):
    """Clear through swing, then a landing with the knee flexed and the ankle plantarflexed: toe first."""
    from schemas import messages as m
    from services.planning.spline import PiecewiseQuintic

    lm = LegModel()
    swing = lm.planar(math.radians(10), 0.92, math.radians(60), 0.0)
    land = lm.planar(math.radians(10), 0.92, math.radians(50), math.radians(-30))
    assert min(swing["toe"][2], swing["heel"][2]) > 0.005                 # premise: clear in swing
    assert land["toe"][2] < -0.005 and land["toe"][2] < land["heel"][2]   # premise: toe first at landing
    msgs = build([S("minjerk", hip_h=0.92, thigh_deg=10)])
    t0 = next(x[2].t for x in msgs if x[1] == "gait/events")
    knee = PiecewiseQuintic([0.0, 0.36, 0.4], np.radians([[60, 0, 0, 0, 0, 0], [50, 0, 0, 0, 0, 0]])).to_msg()
    ankle = PiecewiseQuintic([0.0, 0.36, 0.4], np.radians([[0, 0, 0, 0, 0, 0], [-30, 0, 0, 0, 0, 0]])).to_msg()
    msgs = [x for x in msgs if x[1] != "plan/trajectory"]
    msgs.append(("sim0", "plan/trajectory", m.PlanTrajectory(t=t0, swing=0, controller="minjerk", status="minjerk",
                                                             knee=knee, ankle=ankle, solve_ms=0.1,
                                                             swing_duration_s=0.4), int(t0 * 1e9)))
    w = metrics.swing_records([Session.from_messages(msgs)], cfg)[0]
    assert w.cf_contact is True and w.cf_clearance_m > 0.005   # no contact before the landing phase, yet a trip


def test_one_rig_per_session(tmp_path, cfg):
    msgs = build(truth_specs())
    p = tmp_path / "two.mcap"
    with mcap_io.McapWriter(p) as w:
        for rig, topic, msg, lt in msgs:
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)
            w.write(f"swingsafe/sim1/{topic}", msg, lt)
    a = Session.load(p)
    b = Session.load(p, rig="sim1")
    assert (a.rig, b.rig) == ("sim0", "sim1")
    assert metrics.analyze([a], cfg, estimation=False)["minjerk"]["swings"] == 3
    assert metrics.analyze([b], cfg, estimation=False)["minjerk"]["swings"] == 3


def test_planner_cycle_excludes_fallbacks_and_baseline():
    from schemas import messages as m
    from services.planning.spline import PiecewiseQuintic

    sp = PiecewiseQuintic.constant(0.0, 0.0, 0.4).to_msg()
    plans = [m.PlanTrajectory(t=i * 0.01, swing=0, controller="reactive", status=st, knee=sp, ankle=sp, solve_ms=ms,
                              fallbacks=fb)
             for i, (st, ms, fb) in enumerate([("ok", 2.0, 0), ("fallback_minjerk", 0.0, 1), ("soft", 4.0, 1),
                                                ("reused", 6.0, 1), ("stale_pose", 0.0, 2)])]
    s = Session(plans=plans)
    ps = metrics.planner_stats([s])
    assert ps["planner_cycles"] == 3 and ps["cycle_ms_p50"] == 4.0 and ps["fallbacks"] == 2
