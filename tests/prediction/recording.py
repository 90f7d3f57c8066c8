"""Synthetic sessions for the prediction tests: stance, swing, stance, … with gait events and poses."""
from __future__ import annotations

import math

from schemas import messages as m
from schemas.topics import key
from services.common.mcap_io import McapWriter
from services.prediction.synth import synthetic_swings

STANCE_S = 0.7
Z3 = [0.0, 0.0, 0.0]


def truth(t, thigh_rad, hip, phase="swing", swing=0):
    t, thigh_rad, hip = float(t), float(thigh_rad), float(hip)
    return m.TruthLeg(t=t, phase=phase, swing=swing, controller="minjerk", hip=[0.0, 0.0, hip], knee=Z3,
                      ankle=Z3, heel=Z3, toe=Z3, thigh_angle_deg=math.degrees(thigh_rad), hip_height_m=hip,
                      knee_deg=5.0, ankle_deg=0.0, grf_n=Z3)


def estimate(t, thigh_rad, hip, phase="swing"):
    t, thigh_rad, hip = float(t), float(thigh_rad), float(hip)
    return m.EstimateLeg(t=t, q=[1.0, 0.0, 0.0, 0.0], p=Z3, v=Z3, hip=[0.0, 0.0, hip], knee=Z3, ankle=Z3,
                         heel=Z3, toe=Z3, thigh_angle_deg=math.degrees(thigh_rad), hip_height_m=hip,
                         cov_diag=[1e-4] * 10, phase=phase)


def session(n_swings: int, seed: int, *, trip_every: int = 0, rate_hz: float = 250.0, with_estimate: bool = False,
            estimate_offset_rad: float = 0.0, unfinished_last: bool = False):
    """``(topic, msg)`` in time order, and the swings laid down (swing time, thigh rad, hip m)."""
    normal = synthetic_swings(n_swings, seed, rate_hz=rate_hz)
    tripped = synthetic_swings(n_swings, seed + 1000, rate_hz=rate_hz, trip=True)
    laid = []
    msgs = []
    t0 = 0.0
    for i in range(n_swings):
        trip = bool(trip_every) and i % trip_every == trip_every - 1
        st, a, h = (tripped if trip else normal)[i]
        for k in range(int(STANCE_S * rate_hz)):          # stance poses: outside every swing
            tt = t0 + k / rate_hz
            msgs.append(("truth/leg", truth(tt, -0.1, 0.9, "stance", i)))
        toe_off = t0 + STANCE_S
        msgs.append(("gait/events", m.GaitEvent(t=toe_off, kind="toe_off", swing=i, controller="minjerk")))
        for tt, aa, hh in zip(st, a, h):
            msgs.append(("truth/leg", truth(toe_off + tt, aa, hh, "swing", i)))
            if with_estimate:
                msgs.append(("estimate/leg", estimate(toe_off + tt, aa + estimate_offset_rad, hh)))
        if trip:
            msgs.append(("truth/trips", m.TruthTrip(t=toe_off + 0.2, swing=i, controller="minjerk", kind="scuff",
                                                    point="toe", impulse_ns=1.0)))
        end = toe_off + st[-1] + 0.5 / rate_hz
        if not (unfinished_last and i == n_swings - 1):
            msgs.append(("gait/events", m.GaitEvent(t=end, kind="heel_strike", swing=i, controller="minjerk")))
            laid.append((st, a, h, trip))
        t0 = end
    msgs.sort(key=lambda x: x[1].t)
    return msgs, laid


def write(path, msgs, rig="sim0"):
    with McapWriter(path) as w:
        for topic, msg in msgs:
            w.write(key(rig, topic), msg, int(round(msg.t * 1e9)))
    return path
