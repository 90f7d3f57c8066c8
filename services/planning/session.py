"""One swing after another, in rig time: the planning service's logic without a bus (§II-C).

:class:`PlanningSession` takes the planning service's inputs as plain calls and returns the
plans to publish as :class:`Outgoing` values; :mod:`services.planning.node` only wires it to
the bus.  Rules:

* **Swings.** ``toe_off`` starts one: its duration is 60% of the stance that just ended (the
  thesis rule; always for minimum-jerk swings), or for reactive swings with
  ``planner.swing_duration = recent_swings`` the median of the last heel-strike swings
  (:meth:`reactive_duration`); its controller comes with the event.  The minimum-jerk plan
  from the joints at toe-off goes out at once.  ``heel_strike`` / ``toe_strike`` end it.
* **Clock.** Every 1/``planner.rate_hz`` of rig time in swing (:meth:`due`), on the poses'
  10 ms grid, one cycle (:meth:`cycle`): a minimum-jerk swing re-publishes its baseline
  (status ``minjerk``); a reactive swing plans from the newest pose and hip forecast.  With
  ``planner.await_forecast`` a reactive cycle waits (:meth:`clock`) for the forecast conditioned
  on its own tick's pose (:meth:`forecast` then returns the plan): the predictor answers each
  pose batch within a few milliseconds, and planning on the forecast before it would react to a
  hip drop 10 ms later (and find no forecast at all on a swing's first cycle).  The wait is
  bounded (issue 23): after ``planner.forecast_wait_ms`` of wall clock (:meth:`expire`, called by
  the node when :meth:`wake_at` has come) the cycle runs on the newest forecast there is, and says
  so (``Outgoing.forecast_age_s`` > 0, counted in ``waits_timed_out``); the next pose batch ends it
  at the latest.
* **Inputs.** The pose (:meth:`pose`: thigh angle, hip height, and a short history for the
  hip rate), the encoders (:meth:`joints`: the newest finite reading from any source), the
  forecast (:meth:`forecast`).  The forecast the planner takes is the GP's with the current
  pose spliced in at the current swing time (:meth:`forecast_arrays`).
* **Fallback.** A pose older than ``planner.pose_max_age_s`` (20 ms) gives the minimum-jerk
  plan from the measured joints, status ``stale_pose``; a missing or old forecast, or input
  the planner refuses, the same with status ``fallback_minjerk``.  The fallback plan is made
  once per episode, and the reactive planner continues from it when fresh inputs return.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.messages import GaitEvent, Joints, PredictHip
from services.planning.minjerk import MinJerkPlanner, SwingPlan
from services.planning.planner import PlanResult, SwingPlanner

RAD = math.pi / 180.0


@dataclass
class Outgoing:
    """A plan to publish: ``plan/trajectory`` fields, the bounds result, and the service state it implies."""
    t: float
    swing_time: float
    knee: Any                       # PiecewiseQuintic
    ankle: Any
    status: str
    solve_ms: float = 0.0
    result: PlanResult | None = None     # the reactive planner's result (bounds for plan/bounds)
    forecast_age_s: float = 0.0          # the forecast's tick behind this cycle's (0: its own tick's)
    state: str = "ok"                    # ok or fallback
    why: str = ""


class PlanningSession:
    def __init__(self, cfg):
        self.cfg = cfg
        self.minjerk = MinJerkPlanner.from_config(cfg)
        self.planner = SwingPlanner.from_config(cfg)
        self.period = 1.0 / cfg["planner.rate_hz"]
        self.in_swing = False
        self.swing = -1
        self.controller = "none"
        self.t_toe_off = math.nan
        self.t_stance_start = math.nan
        self.duration = math.nan
        self.baseline: SwingPlan | None = None
        self.swing_history: deque[float] = deque(maxlen=int(cfg["planner.duration_history"]))
        self.fallback_plan: SwingPlan | None = None
        self.last_cycle_t = -math.inf
        self.joints_msg: Joints | None = None
        self.pose_t = -math.inf
        self.pose_thigh = math.nan
        self.pose_hip = math.nan
        self.hip_hist: deque[tuple[float, float]] = deque(maxlen=64)
        self.forecast_msg: PredictHip | None = None
        self.fallbacks = 0
        self.stale = 0
        self.planner_errors = 0
        self.pending_t: float | None = None      # a reactive cycle waiting for its forecast
        self.pending_until: float | None = None  # ... until this wall-clock time (monotonic s), if bounded
        self.waited_out = 0                        # cycles that ran before their forecast came (next pose)
        self.waits_timed_out = 0                   # ... because the bounded wait ran out

    def reconfigure(self, cfg) -> None:
        """Live tuning: new planners from ``cfg`` that keep the counters and the swing in progress."""
        old = self.planner
        self.cfg = cfg
        self.minjerk = MinJerkPlanner.from_config(cfg)
        self.planner = SwingPlanner.from_config(cfg)
        self.planner.qp_failures, self.planner.soft_count = old.qp_failures, old.soft_count
        self.planner.reference, self.planner.knee, self.planner.ankle = old.reference, old.knee, old.ankle
        self.planner._last_t, self.planner._duration = old._last_t, old._duration
        self.period = 1.0 / cfg["planner.rate_hz"]

    # ------------------------------------------------------------ inputs
    def pose(self, t: float, thigh_deg: float, hip_m: float) -> None:
        if math.isfinite(t) and math.isfinite(thigh_deg) and math.isfinite(hip_m) and t >= self.pose_t:
            self.pose_t, self.pose_thigh, self.pose_hip = t, thigh_deg * RAD, hip_m
            self.hip_hist.append((t, hip_m))

    def joints(self, j: Joints) -> None:
        """The newest finite encoder reading (from whichever stream has the newer one)."""
        if (self.joints_msg is None or j.t >= self.joints_msg.t) and all(
                math.isfinite(v) for v in (j.t, j.knee_deg, j.knee_vel_dps, j.ankle_deg, j.ankle_vel_dps)):
            self.joints_msg = j

    def forecast(self, fc: PredictHip, with_bounds: bool = False) -> Outgoing | None:
        """A forecast; the waiting cycle's plan once it is the forecast of that cycle's tick."""
        self.forecast_msg = fc
        t = self.pending_t
        if t is not None and fc.swing == self.swing and fc.t >= t - 1e-9:
            self.pending_t = self.pending_until = None
            return self.cycle(t, with_bounds)
        return None

    def clock(self, t: float, with_bounds: bool = False, now: float | None = None) -> list[Outgoing]:
        """The pose stream's rig time ``t`` (arrived at wall-clock ``now``, monotonic s): the cycles due now
        (a waiting one that ran out of time first), or none while a reactive cycle waits for its forecast
        (:meth:`forecast`; at most ``planner.forecast_wait_ms`` when ``now`` is given: :meth:`expire`)."""
        out = []
        if self.pending_t is not None:
            self.waited_out += 1
            out.append(self.cycle(self.pending_t, with_bounds))
            self.pending_t = self.pending_until = None
        if not self.due(t):
            return out
        if (self.controller == "reactive" and self.cfg["planner.await_forecast"]
                and t - self.pose_t <= self.cfg["planner.pose_max_age_s"]):
            self.pending_t = t
            wait_s = float(self.cfg["planner.forecast_wait_ms"]) * 1e-3
            self.pending_until = now + wait_s if now is not None and wait_s > 0 else None
            return out
        out.append(self.cycle(t, with_bounds))
        return out

    def wake_at(self) -> float | None:
        """The wall-clock time (monotonic s) by which :meth:`expire` must be called, or None."""
        return self.pending_until

    def expire(self, now: float, with_bounds: bool = False) -> Outgoing | None:
        """The waiting cycle, on the newest forecast there is, once its bounded wait has run out."""
        if self.pending_t is None or self.pending_until is None or now < self.pending_until:
            return None
        t = self.pending_t
        self.pending_t = self.pending_until = None
        self.waits_timed_out += 1
        return self.cycle(t, with_bounds)

    def pose_age(self, t: float) -> float:
        return t - self.pose_t

    def hip_rate(self, window_s: float = 0.02) -> float | None:
        """Measured dz_h/dt (m/s) over about the last ``window_s`` of poses, or None."""
        h = self.hip_hist
        if len(h) < 2:
            return None
        t1, z1 = h[-1]
        for t0, z0 in reversed(h):
            if t1 - t0 >= window_s - 1e-9:
                return (z1 - z0) / (t1 - t0)
        return None

    # ------------------------------------------------------------ swings
    def event(self, ev: GaitEvent) -> Outgoing | None:
        """A gait event; at toe-off, the baseline plan to publish (None for controller ``none``)."""
        self.pending_t = None
        if ev.kind == "toe_off":
            prev_stance = ev.t - self.t_stance_start if math.isfinite(self.t_stance_start) else None
            self.in_swing = True
            self.swing = ev.swing
            self.controller = ev.controller
            self.t_toe_off = ev.t
            self.duration = self.minjerk.swing_duration(prev_stance)
            if self.controller == "reactive":
                self.duration = self.reactive_duration(self.duration)
            self.forecast_msg = None
            self.fallback_plan = None
            self.last_cycle_t = -math.inf
            ks, as_ = self.joint_state()
            self.baseline = self.minjerk.plan(self.duration, ks[0], ks[1], as_[0], as_[1])
            if self.controller == "reactive":
                self.planner.start_swing(self.duration, ks + (0.0,), as_ + (0.0,))
            if self.controller == "none":
                return None
            # cycles on the poses' 10 ms grid: the first comes with the next batch, within a period
            self.last_cycle_t = math.floor(ev.t / self.period + 1e-6) * self.period
            return Outgoing(ev.t, 0.0, self.baseline.knee, self.baseline.ankle, "minjerk")
        if ev.kind in ("heel_strike", "toe_strike"):
            if self.in_swing and ev.kind == "heel_strike" and math.isfinite(self.t_toe_off):
                # only normal landings: a toe strike ends the swing early by definition
                self.swing_history.append(ev.t - self.t_toe_off)
            self.in_swing = False
            self.t_stance_start = ev.t
        return None

    def reactive_duration(self, stance_rule_s: float) -> float:
        """Swing duration for a reactive swing.

        The thesis rule (60% of the previous stance) is kept for the baseline.  For the reactive
        planner the median of the last heel-strike swing durations predicts the landing better: a
        trip lengthens the next stance, so the rule plans the following swing too long and the knee
        is still flexed at landing (a toe strike).  The rule stands in until 3 swings are known.
        """
        if self.cfg["planner.swing_duration"] != "recent_swings" or len(self.swing_history) < 3:
            return stance_rule_s
        mp = self.minjerk.p
        return float(np.clip(np.median(self.swing_history), mp.min_swing_s, mp.max_swing_s))

    def joint_state(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(knee, knee rate), (ankle, ankle rate) in rad, rad/s: the encoders, or the baseline's end."""
        j = self.joints_msg
        if j is None:
            mp = self.minjerk.p
            return (mp.knee_final, 0.0), (mp.ankle_final, 0.0)
        return (j.knee_deg * RAD, j.knee_vel_dps * RAD), (j.ankle_deg * RAD, j.ankle_vel_dps * RAD)

    # ------------------------------------------------------------ cycles
    def due(self, t: float) -> bool:
        """Rig time ``t`` has come: True once per planner period in swing (and then counted as cycled)."""
        if not self.in_swing or self.controller == "none" or self.baseline is None:
            return False
        if t - self.last_cycle_t < self.period - 1e-6:
            return False
        self.last_cycle_t = t
        return True

    def cycle(self, t: float, with_bounds: bool = False) -> Outgoing:
        st = t - self.t_toe_off
        if self.controller == "minjerk":
            return Outgoing(t, 0.0, self.baseline.knee, self.baseline.ankle, "minjerk")
        ks, as_ = self.joint_state()
        if t - self.pose_t > self.cfg["planner.pose_max_age_s"]:
            self.stale += 1
            return self._fallback(t, st, ks, as_, "stale_pose", f"pose {1e3 * (t - self.pose_t):.0f} ms old")
        fc = self.forecast_msg
        if (fc is None or fc.swing != self.swing or t - fc.t > self.cfg["planner.forecast_max_age_s"]
                or not fc.horizon_s):
            return self._fallback(t, st, ks, as_, "fallback_minjerk", "no fresh hip forecast")
        try:
            ft, th, sth, zh, szh, prior = self.forecast_arrays(fc, st)
            res = self.planner.plan(st, self.duration, ks, as_, ft, th, sth, zh, szh, with_bounds=with_bounds,
                                    height_prior=prior, height_rate=self.hip_rate())
        except ValueError as e:
            self.planner_errors += 1
            return self._fallback(t, st, ks, as_, "fallback_minjerk", f"planner refused input: {e}")
        self.fallback_plan = None
        return Outgoing(t, st, res.knee, res.ankle, res.status, res.cycle_ms, res,
                        forecast_age_s=max(0.0, round(t - fc.t, 6)))

    def forecast_arrays(self, fc: PredictHip, st: float):
        """Forecast arrays in rad/m, with the current pose prepended at the current swing time."""
        ft = np.asarray(fc.horizon_s, float)
        th = np.asarray(fc.thigh_angle_deg, float) * RAD
        sth = np.asarray(fc.thigh_angle_std, float) * RAD
        zh = np.asarray(fc.hip_height_m, float)
        szh = np.asarray(fc.hip_height_std, float)
        n = ft.size
        if not (th.size == sth.size == zh.size == szh.size == n):
            raise ValueError("forecast arrays differ in length")
        prior = np.asarray(fc.hip_height_prior_m, float) if len(fc.hip_height_prior_m) == n and n else None
        keep = ft > st + 1e-6
        prior_now = float(np.interp(st, ft, prior)) if prior is not None else math.nan
        ft, th, sth, zh, szh = ft[keep], th[keep], sth[keep], zh[keep], szh[keep]
        ft = np.concatenate([[st], ft])
        th = np.concatenate([[self.pose_thigh], th])
        sth = np.concatenate([[0.0], sth])
        zh = np.concatenate([[self.pose_hip], zh])
        szh = np.concatenate([[0.0], szh])
        if prior is not None:
            prior = np.concatenate([[prior_now], prior[keep]])
        return ft, th, sth, zh, szh, prior

    def _fallback(self, t: float, st: float, ks, as_, status: str, why: str) -> Outgoing:
        """Minimum jerk from the measured joint state, computed once per fallback episode."""
        if self.fallback_plan is None:
            self.fallbacks += 1
            self.fallback_plan = self.minjerk.replan(st, self.duration, ks, as_)
            # when fresh inputs return, the reactive planner continues from what was commanded
            self.planner.knee, self.planner.ankle = self.fallback_plan.knee, self.fallback_plan.ankle
        fp = self.fallback_plan
        return Outgoing(t, st, fp.knee, fp.ankle, status, state="fallback", why=why)
