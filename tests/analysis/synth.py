"""Constructed sessions whose metrics are known by construction (no simulator involved)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from schemas import messages as m
from services.planning.spline import PiecewiseQuintic

DT = 0.001
STANCE_S = 0.6
SWING_S = 0.4
STANCE_GRF_N = 700.0


@dataclass
class SwingSpec:
    controller: str = "minjerk"
    hip_h: float = 0.92              # constant hip height in swing, m
    thigh_deg: float = 10.0          # constant thigh angle in swing, deg
    toe_z: float = 0.05              # constant true toe height in swing, m
    landing_knee_deg: float = 2.0    # knee angle around the strike
    grf_n: float = 0.0               # |GRF| during swing, N
    trips: list[str] = field(default_factory=list)   # truth/trips kinds in this swing
    plan_knee_deg: float = 60.0      # desired knee (constant) after the first, decoy plan
    plan_ankle_deg: float = 0.0
    decoy_knee_deg: float | None = None   # a first plan, replaced 5 ms later (before the checked window)
    minjerk_ref_knee_deg: float | None = None  # plan/bounds min-jerk reference (reactive swings)
    end_kind: str = "heel_strike"
    solve_ms: list[float] = field(default_factory=list)


def _spline(deg: float) -> m.Spline:
    return PiecewiseQuintic.constant(math.radians(deg), 0.0, SWING_S).to_msg()


def build(specs: list[SwingSpec], rig: str = "sim0", truth: bool = True, load: bool = True,
          joints: bool = True, qp_failures_status: int | None = None) -> list[tuple[str, str, object, int]]:
    """Messages ``(rig, topic, msg, log_time_ns)`` of a session: stance, swing, stance, swing, ..., stance."""
    n_steps = int(round((len(specs) * (STANCE_S + SWING_S) + STANCE_S) / DT))
    t = np.round(np.arange(n_steps) * DT, 9)
    phase = np.zeros(n_steps, int)
    swing_of = np.full(n_steps, -1)
    for i in range(len(specs)):
        a = int(round((i * (STANCE_S + SWING_S) + STANCE_S) / DT))
        b = a + int(round(SWING_S / DT))
        phase[a:b] = 1
        swing_of[a:b] = i
    msgs: list[tuple[str, str, object, int]] = []

    def put(topic, msg):
        msgs.append((rig, topic, msg, int(round(msg.t * 1e9))))

    # the knee shows the landing angle over the last 20 ms of swing and the first 20 ms of stance
    knee_arr = np.full(n_steps, 5.0)
    for j, s in enumerate(specs):
        a = int(round((j * (STANCE_S + SWING_S) + STANCE_S) / DT))
        b = a + int(round(SWING_S / DT))
        knee_arr[b - 20:b + 20] = s.landing_knee_deg
    last_swing = 0
    for k in range(n_steps):
        sw = phase[k] == 1
        if sw:
            last_swing = int(swing_of[k])
        sp = specs[last_swing] if specs else SwingSpec()
        knee = float(knee_arr[k])
        grf = sp.grf_n if sw else STANCE_GRF_N
        hip_h = sp.hip_h if sw else 0.95
        thigh = sp.thigh_deg if sw else 0.0
        toe_z = sp.toe_z if sw else 0.0
        ctrl = sp.controller if specs else "minjerk"
        if truth:
            put("truth/leg", m.TruthLeg(
                t=float(t[k]), phase="swing" if sw else "stance", swing=int(last_swing), controller=ctrl,
                hip=[0.0, 0.0, hip_h], knee=[0.0, 0.0, 0.5], ankle=[0.0, 0.0, 0.1], heel=[0.0, 0.0, toe_z + 0.01],
                toe=[0.1, 0.0, toe_z], thigh_angle_deg=thigh, hip_height_m=hip_h, knee_deg=knee, ankle_deg=0.0,
                grf_n=[0.0, 0.0, grf]))
        if load:
            put("sensors/load", m.Load(t=float(t[k]), force_n=[0.6 * grf, 0.0, 0.8 * grf]))
        if joints:
            put("sensors/joints", m.Joints(t=float(t[k]), knee_deg=knee, knee_vel_dps=0.0, ankle_deg=0.0,
                                           ankle_vel_dps=0.0))
    for i, sp in enumerate(specs):
        a = int(round((i * (STANCE_S + SWING_S) + STANCE_S) / DT))
        b = a + int(round(SWING_S / DT))
        t0, t1 = float(t[a]), float(t[b])
        put("gait/events", m.GaitEvent(t=t0, kind="toe_off", swing=i, controller=sp.controller))
        put("gait/events", m.GaitEvent(t=t1, kind=sp.end_kind, swing=i, controller=sp.controller))
        for kind in sp.trips:
            put("truth/trips", m.TruthTrip(t=t0 + 0.2, swing=i, controller=sp.controller, kind=kind, point="toe",
                                           impulse_ns=1.0))
        plans = []
        if sp.decoy_knee_deg is not None:
            plans.append((t0, 0.0, sp.decoy_knee_deg))
            plans.append((t0 + 0.005, 0.005, sp.plan_knee_deg))
        else:
            plans.append((t0, 0.0, sp.plan_knee_deg))
        status = "minjerk" if sp.controller == "minjerk" else "ok"
        solve = sp.solve_ms or [0.5]
        for j, (pt, st, kd) in enumerate(plans):
            put("plan/trajectory", m.PlanTrajectory(
                t=pt, swing=i, controller=sp.controller, status=status, knee=_spline(kd),
                ankle=_spline(sp.plan_ankle_deg), solve_ms=solve[j % len(solve)], swing_time=st,
                swing_duration_s=SWING_S))
        for j in range(len(plans), len(solve)):  # more plans, later in the swing, same trajectory
            put("plan/trajectory", m.PlanTrajectory(
                t=t0 + 0.01 * j, swing=i, controller=sp.controller, status=status, knee=_spline(sp.plan_knee_deg),
                ankle=_spline(sp.plan_ankle_deg), solve_ms=solve[j], swing_time=0.01 * j, swing_duration_s=SWING_S))
        if sp.minjerk_ref_knee_deg is not None:
            samples = list(np.linspace(0.0, SWING_S, 11))
            jb = m.JointBounds(toe_lower=[0.0] * 11, toe_upper=[90.0] * 11, heel_lower=[0.0] * 11,
                               heel_upper=[90.0] * 11, region_lower=[[0.0] * 11], region_upper=[[90.0] * 11],
                               path=[0], lower=[0.0] * 11, upper=[90.0] * 11)
            put("plan/bounds", m.PlanBounds(t=t0, sample_s=samples, knee=jb, ankle=jb, swing=i,
                                            minjerk_knee_deg=[sp.minjerk_ref_knee_deg] * 11,
                                            minjerk_ankle_deg=[0.0] * 11))
    if qp_failures_status is not None:
        put("status/planning", m.Status(service="planning", t=float(t[-1]), wall_time=0.0, rate_hz=100.0,
                                        lateness_ms=0.0, drops=0,
                                        counters={"qp_failures": float(qp_failures_status), "fallbacks": 1.0}))
    msgs.sort(key=lambda x: x[3])
    return msgs
