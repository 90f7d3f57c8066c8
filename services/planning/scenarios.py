"""Synthetic swings for driving the planners offline (tests, bench, quick studies).

A smooth, deterministic swing shaped like the calibrated default user of the
rig (thigh −8° at toe-off to a ≈32° peak, hip rising ≈4 cm), with an optional
elicitation drop of the hip (a raised-cosine dip).  Hip height is set so the
toe is at the ground at toe-off with the typical toe-off joint angles, as
the rig's fitting does.  :func:`follow` runs a planner at 100 Hz with the joints
following each plan perfectly — the paper's counterfactual analysis — and
returns the foot clearance along the way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.leg_model import LegModel, LegParams

TOE_OFF_KNEE = math.radians(38.0)
TOE_OFF_KNEE_VEL = math.radians(250.0)
TOE_OFF_ANKLE = math.radians(-12.0)
TOE_OFF_ANKLE_VEL = math.radians(60.0)


@dataclass
class Swing:
    t: np.ndarray        # swing time, s, 1 kHz
    thigh: np.ndarray    # rad
    hip: np.ndarray      # m
    duration_s: float    # planned swing duration (60% of stance)


def synthetic_swing(drop_m: float = 0.0, drop_onset_s: float = 0.05, drop_len_s: float = 0.25,
                    duration_s: float = 0.40, leg: LegParams | None = None,
                    thigh_scale: float = 1.0) -> Swing:
    """A swing of ``duration_s`` with a hip dip of ``drop_m`` starting at ``drop_onset_s``."""
    t = np.arange(0.0, duration_s + 0.06, 0.001)
    u = np.clip(t / duration_s, 0.0, 1.2)
    # thigh: smooth rise from −8° to a peak ≈ 33° at 80% of swing, easing to ≈ 28° at landing
    thigh_deg = -8.0 + thigh_scale * (41.0 * np.sin(0.5 * np.pi * np.clip(u / 0.8, 0, 1)) ** 2
                                      - 5.0 * np.clip((u - 0.8) / 0.2, 0, None) ** 2)
    thigh = np.radians(thigh_deg)
    hip_rise = 0.038 * np.sin(0.5 * np.pi * np.clip(u / 0.9, 0, 1)) ** 2
    ph = np.clip((t - drop_onset_s) / drop_len_s, 0.0, 1.0)
    dip = drop_m * 0.5 * (1 - np.cos(2 * np.pi * ph))
    model = LegModel(leg or LegParams())
    toe0 = model.planar(thigh[0], 0.0, TOE_OFF_KNEE, TOE_OFF_ANKLE)["toe"][2]
    hip = -toe0 + hip_rise - dip
    return Swing(t, thigh, hip, duration_s)


@dataclass
class FollowResult:
    min_clearance_m: float           # over the swing until landing, both foot points, 1 kHz
    min_clearance_t: float
    statuses: list
    cycle_ms: list
    qp_ms: list
    knee: np.ndarray                 # executed knee, rad, 1 kHz
    ankle: np.ndarray


def follow(planner, swing: Swing, forecast_std_deg: float = 2.0, forecast_std_m: float = 0.01,
           oracle: bool = True, rate_hz: float = 100.0, reactive: bool = True,
           forecast: str | None = None) -> FollowResult:
    """Replan at ``rate_hz`` with the joints following the plan perfectly; clearance at 1 kHz.

    ``planner`` is a :class:`~services.planning.planner.SwingPlanner`; with
    ``reactive=False`` the minimum-jerk plan from toe-off is followed instead.
    ``forecast``: ``"oracle"`` (the true future hip; the default, or ``oracle=True``),
    ``"nominal"`` (the no-drop swing: a forecast that never sees the dip) or
    ``"offset"`` (the no-drop swing shifted by the hip's current deviation from it — a
    crude stand-in for a forecast conditioned on the latest measurements).
    """
    from services.planning.minjerk import MinJerkPlanner  # local: avoid a cycle at import

    D = swing.duration_s
    model = LegModel(planner.leg)
    ks = (TOE_OFF_KNEE, TOE_OFF_KNEE_VEL, 0.0)
    as_ = (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, 0.0)
    mj = MinJerkPlanner() if planner is None else planner.minjerk
    plan = mj.plan(D, ks[0], ks[1], as_[0], as_[1])
    knee_s, ankle_s = plan.knee, plan.ankle
    if reactive:
        planner.reset()
        planner.start_swing(D, ks, as_)
    kind = forecast or ("oracle" if oracle else "nominal")
    if kind not in ("oracle", "nominal", "offset"):
        raise ValueError(f"forecast must be oracle, nominal or offset, got {kind!r}")
    nominal = synthetic_swing(0.0, duration_s=D, leg=planner.leg)
    n_end = int(round(D * 1000))
    knee = np.empty(n_end + 1)
    ankle = np.empty(n_end + 1)
    statuses, cyc, qpm = [], [], []
    step = int(round(1000 / rate_hz))
    for i in range(n_end + 1):
        t = swing.t[i]
        if reactive and i % step == 0 and i < n_end:
            st_k = (knee_s.eval(t), knee_s.eval(t, 1))
            st_a = (ankle_s.eval(t), ankle_s.eval(t, 1))
            ft = swing.t[i::5]
            if kind == "oracle":
                hip = swing.hip[i::5]
            elif kind == "nominal":
                hip = nominal.hip[i::5]
            else:
                hip = nominal.hip[i::5] + (swing.hip[i] - nominal.hip[i])
            res = planner.plan(t, D, st_k, st_a, ft, swing.thigh[i::5], np.full(ft.size, math.radians(forecast_std_deg)),
                               hip, np.full(ft.size, forecast_std_m), with_bounds=False)
            knee_s, ankle_s = res.knee, res.ankle
            statuses.append(res.status)
            cyc.append(res.cycle_ms)
            qpm.append(res.qp_ms)
        knee[i] = knee_s.eval(t)
        ankle[i] = ankle_s.eval(t)
    P = model.planar(swing.thigh[:n_end + 1], swing.hip[:n_end + 1], knee, ankle)
    z = np.minimum(P["toe"][:, 2], P["heel"][:, 2])
    # the last 15% of swing is the landing approach: the heel is meant to reach the ground there
    upto = int(0.85 * n_end)
    # skip the first 10 ms: at toe-off the toe is on the ground by construction
    z_mid = z[10:upto]
    k = int(np.argmin(z_mid))
    return FollowResult(float(z_mid[k]), float(swing.t[10 + k]), statuses, cyc, qpm, knee, ankle)
