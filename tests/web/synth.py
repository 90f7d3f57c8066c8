"""A synthetic lab for dashboard tests: realistic swing-phase traffic over a real zenoh router.

``python -m tests.web.synth ENDPOINT [--rig R] [--services a,b] [--t0 EPOCH]`` publishes, in real
time, what the rig, estimator, predictor and planner would: ``estimate/leg`` and ``truth/leg``
samples at 1 kHz in 10-sample ``estimate/batch`` and ``truth/batch`` messages, ``gait/events``, ``truth/trips`` (one swing in four), ``predict/hip``, ``plan/trajectory``
and ``plan/bounds`` at 100 Hz in swing, and for each name in ``--services`` a 2 Hz
``status/{name}`` heartbeat with a liveliness token.  The kinematics come from the one leg model.

Rig time is ``t = wall time − t0``, so a test knows exactly when each estimate was published.
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time

import numpy as np
import zenoh

from schemas import topics
from schemas.messages import (EstimateBatch, EstimateLeg, GaitEvent, JointBounds, PlanBounds, PlanTrajectory,
                              PredictHip, Spline, Status, TruthBatch, TruthLeg, TruthTrip)
from services.common.batcher import Batcher
from services.common.bus import Bus, zenoh_config
from services.common.leg_model import LegModel, rot_y
from services.planning.spline import quintic_boundary

STANCE_S = 0.62
SWING_S = 0.42
PERIOD = STANCE_S + SWING_S
SPEED = 1.1          # m/s
STEP = SPEED * PERIOD


def gait(t: float, k_trip: bool = False):
    """(phase, swing index, swing time, thigh deg, hip height m, knee deg, ankle deg) at rig time t."""
    k = int(t // PERIOD)
    u = t - k * PERIOD
    if u < STANCE_S:
        s = u / STANCE_S
        thigh = 25.0 - 35.0 * s
        hip_h = 0.90 + 0.02 * math.sin(math.pi * s)
        knee = 5.0 + 10.0 * math.sin(math.pi * s) ** 2 + (30.0 * max(0.0, s - 0.8) / 0.2)
        ankle = -5.0 + 12.0 * s - (15.0 * max(0.0, s - 0.75) / 0.25)
        return "stance", k, -1.0, thigh, hip_h, knee, ankle
    s = (u - STANCE_S) / SWING_S
    thigh = -10.0 + 35.0 * (1 - math.cos(math.pi * min(s / 0.8, 1.0))) / 2
    dip = 0.05 * math.sin(math.pi * s) if k % 4 == 1 else 0.0      # trip elicitation: the hip drops
    hip_h = 0.905 - 0.015 * math.sin(math.pi * s) - dip
    knee = 36.0 + 30.0 * math.sin(math.pi * min(s / 0.5, 1.0) / 2) if s < 0.5 else 66.0 - 64.0 * (s - 0.5) / 0.5
    ankle = -20.0 + 22.0 * min(s / 0.5, 1.0) - 7.0 * max(0.0, s - 0.5) / 0.5
    return "swing", k, u - STANCE_S, thigh, hip_h, knee, ankle


ANCHOR_S = 0.2       # the estimator re-anchors its step frame this long into a stance


def u_stance(t: float) -> float:
    """Time since the current stance began (valid in stance)."""
    return t - (t // PERIOD) * PERIOD


def knee_plan(s: float) -> float:
    x = min(max(s / SWING_S, 0.0), 1.0)
    return 36.0 + 30.0 * abs(math.sin(math.pi * x)) ** 0.8 * (1 - 0.5 * x) + 2.0 * x


def ankle_plan(s: float) -> float:
    x = min(max(s / SWING_S, 0.0), 1.0)
    return -20.0 + 24.0 * math.sin(math.pi * x / 1.2) - 9.0 * x


def spline_of(f, s0: float, s1: float, n: int = 4) -> Spline:
    knots = np.linspace(s0, s1, n + 1)
    h = 1e-3

    def st(x):
        return f(x), (f(x + h) - f(x - h)) / (2 * h), (f(x + h) - 2 * f(x) + f(x - h)) / h ** 2

    coeffs = [quintic_boundary(*st(a), *st(b), b - a).tolist() for a, b in zip(knots[:-1], knots[1:])]
    return Spline(knots_s=knots.tolist(), coeffs=coeffs)


def bounds_of(plan, s: np.ndarray, swing_t: float, width: float) -> JointBounds:
    mid = plan(s)
    half = s <= swing_t + (SWING_S - swing_t) / 2         # ground bounds over the first half only
    nan = np.full(s.shape, np.nan)
    toe_lo = np.where(half, mid - width, nan)
    heel_lo = np.where(half, mid - 1.6 * width, nan)
    toe_up = np.where(half & (s < swing_t + 0.08), mid + 3 * width, nan)
    heel_up = nan.copy()
    r0_lo, r0_up = mid - width, mid + 2.5 * width
    r1_lo, r1_up = np.where(half, mid + 3 * width, nan), np.where(half, mid + 5 * width, nan)
    return JointBounds(toe_lower=toe_lo.tolist(), toe_upper=toe_up.tolist(), heel_lower=heel_lo.tolist(),
                       heel_upper=heel_up.tolist(), region_lower=[r0_lo.tolist(), r1_lo.tolist()],
                       region_upper=[r0_up.tolist(), r1_up.tolist()], path=[0],
                       lower=r0_lo.tolist(), upper=r0_up.tolist())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("connect")
    ap.add_argument("--rig", default="sim0")
    ap.add_argument("--services", default="acquisition,estimation,planning")
    ap.add_argument("--t0", type=float, default=None)
    a = ap.parse_args(argv)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    t0 = a.t0 if a.t0 is not None else time.time()
    model = LegModel()
    services = [s for s in a.services.split(",") if s]
    with Bus(zenoh.open(zenoh_config("client", connect=a.connect)), a.rig, "synth") as bus:
        pub = {n: bus.publisher(n) for n in topics.TOPICS}
        est_b = Batcher(pub["estimate/batch"], lambda t_, ss: EstimateBatch(t=t_, samples=ss))
        tru_b = Batcher(pub["truth/batch"], lambda t_, ss: TruthBatch(t=t_, samples=ss))
        st_pub = {s: bus.publisher(f"status/{s}") for s in services}
        tokens = [bus.session.liveliness().declare_token(topics.liveliness_key(a.rig, s)) for s in services]
        print("ready", flush=True)
        last_phase, last_k = None, -1
        next_hb = 0.0
        next_100 = 0.0
        n = 0
        cond: list = []
        qp_fail = 0
        foot = hip_x = anchor = None
        foot_k = anchor_k = -1
        t_prev = 0.0
        while not stop:
            now = time.time()
            t = now - t0
            phase, k, swing_t, thigh, hip_h, knee, ankle = gait(t)
            ctrl = "reactive" if k % 2 else "minjerk"
            if phase != last_phase:
                est_b.flush()
                tru_b.flush()
                if phase == "swing":
                    pub["gait/events"].put(GaitEvent(t=t, kind="toe_off", swing=k, controller=ctrl))
                    cond = []
                elif last_phase is not None:
                    pub["gait/events"].put(GaitEvent(t=t, kind="heel_strike", swing=last_k, controller=ctrl))
                last_phase, last_k = phase, k
            # world truth: the stance toe stays planted (the hip vaults over it), the hip moves on at
            # SPEED in swing; the estimator's step frame is re-anchored on the planted toe ANCHOR_S
            # into each stance, as the EKF does (ekf.toe_delay_s)
            R = rot_y(-math.radians(thigh))
            rel = model.forward(np.array([0.0, 0.0, hip_h]), R, math.radians(knee), math.radians(ankle))
            if phase == "stance":
                if foot is None or k != foot_k:
                    foot, foot_k = (hip_x + rel["toe"][0]) if hip_x is not None else rel["toe"][0], k
                hip_x = foot - rel["toe"][0]
                if anchor is None or (k != anchor_k and u_stance(t) >= ANCHOR_S):
                    anchor, anchor_k = np.array([foot, 0.0, 0.0]), k
            else:
                hip_x = (hip_x if hip_x is not None else 0.0) + SPEED * max(0.0, t - t_prev)
                if anchor is None:
                    anchor = np.zeros(3)
            t_prev = t
            pts = {n: v + np.array([hip_x, 0.0, 0.0]) for n, v in rel.items() if n != "beam"}
            qi, pi = model.imu_pose_from_hip(pts["hip"] - anchor + [0.01, 0, 0], R)
            est = {p: (pts[p] - anchor + np.array([0.01, 0.0, 0.003 * math.sin(7 * t)])).tolist()
                   for p in ("hip", "knee", "ankle", "heel", "toe")}
            est_b.add(EstimateLeg(
                t=t, q=qi.tolist(), p=pi.tolist(), v=[SPEED, 0.0, 0.0], **est, thigh_angle_deg=thigh + 0.3,
                hip_height_m=hip_h + 0.003, cov_diag=[1e-4] * 10, phase=phase, knee_deg=knee, ankle_deg=ankle,
                lidar_used=phase == "swing", sensor_t=t))
            tru_b.add(TruthLeg(
                t=t, phase=phase, swing=k, controller=ctrl,
                **{p: pts[p].tolist() for p in ("hip", "knee", "ankle", "heel", "toe")},
                thigh_angle_deg=thigh, hip_height_m=hip_h, knee_deg=knee, ankle_deg=ankle, grf_n=[0.0, 0.0, 0.0]))
            if phase == "swing" and now >= next_100:
                next_100 = now + 0.01
                cond = (cond + [(swing_t, thigh, hip_h)])[-10:]
                hz = np.linspace(swing_t, SWING_S, 25)
                fut = [gait(t + (h - swing_t)) for h in hz.tolist()]
                grow = np.sqrt(np.maximum(hz - swing_t, 0.0)) + 0.2
                pub["predict/hip"].put(PredictHip(
                    t=t, swing_time=swing_t, horizon_s=hz.tolist(),
                    thigh_angle_deg=[f[3] + 1.5 for f in fut], thigh_angle_std=(1.5 * grow).tolist(),
                    hip_height_m=[f[4] - 0.005 for f in fut], hip_height_std=(0.01 * grow).tolist(),
                    swing=k, n_conditioning=len(cond), cond_time_s=[c[0] for c in cond],
                    cond_thigh_angle_deg=[c[1] for c in cond], cond_hip_height_m=[c[2] for c in cond], sensor_t=t))
                s = np.linspace(swing_t, SWING_S, 16)
                status = "ok" if (n // 37) % 9 else "reused"
                qp_fail += status == "reused"
                pub["plan/trajectory"].put(PlanTrajectory(
                    t=t, swing=k, controller=ctrl, status=status, knee=spline_of(knee_plan, swing_t, SWING_S),
                    ankle=spline_of(ankle_plan, swing_t, SWING_S), solve_ms=1.5 + 0.5 * math.sin(t),
                    swing_time=swing_t, swing_duration_s=SWING_S, qp_failures=qp_fail, fallbacks=0,
                    sensor_t=t, mode="bounds"))
                kp = np.vectorize(knee_plan)
                ap_ = np.vectorize(ankle_plan)
                pub["plan/bounds"].put(PlanBounds(
                    t=t, sample_s=s.tolist(), knee=bounds_of(kp, s, swing_t, 8.0),
                    ankle=bounds_of(ap_, s, swing_t, 4.0), swing=k,
                    minjerk_knee_deg=(kp(s) - 6 * np.sin(np.pi * s / SWING_S)).tolist(),
                    minjerk_ankle_deg=(ap_(s) - 3 * np.sin(np.pi * s / SWING_S)).tolist()))
                if k % 4 == 1 and abs(swing_t - 0.15) < 0.006:
                    pub["truth/trips"].put(TruthTrip(t=t, swing=k, controller=ctrl, kind="scuff", point="toe",
                                                     impulse_ns=0.8, position=pts["toe"].tolist()))
            if now >= next_hb:
                next_hb = now + 0.5
                for s_, p in st_pub.items():
                    p.put(Status(service=s_, t=t, wall_time=now, rate_hz=1000.0 if s_ != "planning" else 100.0,
                                 lateness_ms=0.4, drops=0, counters={"lidar_rejections": 3.0} if s_ == "estimation" else {},
                                 pid=os.getpid()))
            n += 1
            # 1 kHz, drift-free
            nxt = t0 + (math.floor((time.time() - t0) * 1000) + 1) / 1000.0
            time.sleep(max(0.0, nxt - time.time()))
        for tok in tokens:
            tok.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main())
