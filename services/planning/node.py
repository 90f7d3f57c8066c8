"""The planning service: a thin shell around :class:`MinJerkPlanner` and :class:`SwingPlanner`.

Message-driven, in rig time:

* ``gait/events``: ``toe_off`` starts a swing — its duration is 60% of the stance
  that just ended (the thesis rule; always for minimum-jerk swings), or for reactive
  swings with ``planner.swing_duration = recent_swings`` the median of the last
  heel-strike swings (see :meth:`PlanningNode.reactive_duration`); its controller comes with the event (the rig picks
  minjerk / reactive per swing during stance); ``heel_strike`` / ``toe_strike``
  end it.  The minimum-jerk plan is published at once at toe-off.
* the pose stream is the clock: ``estimate/batch`` (or ``truth/batch`` when
  ``planner.pose_source = truth``) arrives at 100 Hz, its newest sample the pose of
  the tick it was sent on; every 1/``planner.rate_hz`` of rig time in swing, one cycle
  runs on it and ``plan/trajectory`` (+ ``plan/bounds``) goes out.  The joint state
  is the encoders' (the estimate's samples carry them; ``sensors/batch`` too, which is
  flushed before each gait event, so a toe-off finds the joints of its own tick).
  While no pose comes (a dead or late estimator), ``sensors/batch`` keeps the clock,
  so the fallback below still goes out every cycle.
  - controller ``minjerk``: the baseline from toe-off, re-published (status ``minjerk``);
  - controller ``reactive``: the latest pose (``estimate/leg``, or ``truth/leg``
    when ``planner.pose_source = truth``) and hip forecast (``predict/hip``) go
    to :meth:`SwingPlanner.plan`.  A pose older than ``planner.pose_max_age_s``
    (20 ms) gives the minimum-jerk fallback from the measured joint state, status
    ``stale_pose``, and the node state ``fallback``; a missing or old forecast, or
    a planner error, gives the same fallback with status ``fallback_minjerk``.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from schemas.messages import EstimateBatch, GaitEvent, Joints, PlanTrajectory, PredictHip, SensorBatch, TruthBatch
from services.common.runtime import Node
from services.planning.minjerk import MinJerkPlanner, SwingPlan
from services.planning.planner import SwingPlanner

RAD = math.pi / 180.0


class PlanningNode(Node):
    name = "planning"
    tick_hz = None

    def setup(self) -> None:
        self.pub = self.publisher("plan/trajectory")
        self.bounds_pub = self.publisher("plan/bounds")
        self.subscribe("gait/events", self.on_event)
        self.subscribe("sensors/batch", self.on_sensors)
        self.subscribe("predict/hip", self.on_forecast)
        if self.cfg["planner.pose_source"] == "truth":
            self.subscribe("truth/batch", self.on_truth)
        else:
            self.subscribe("estimate/batch", self.on_estimate)
        self._build()
        # swing bookkeeping
        self.in_swing = False
        self.swing = -1
        self.controller = "none"
        self.t_toe_off = math.nan
        self.t_stance_start = math.nan
        self.duration = math.nan
        self.baseline: SwingPlan | None = None
        self.swing_history: deque[float] = deque(maxlen=int(self.cfg["planner.duration_history"]))
        self.fallback_plan: SwingPlan | None = None
        self.last_cycle_t = -math.inf
        # latest inputs
        self.joints: Joints | None = None
        self.pose_t = -math.inf
        self.pose_thigh = math.nan
        self.pose_hip = math.nan
        self.hip_hist: deque[tuple[float, float]] = deque(maxlen=64)
        self.forecast: PredictHip | None = None
        # counters
        self.cycle_ms: deque[float] = deque(maxlen=500)
        self.fallbacks = 0
        self.stale = 0
        self.published = 0
        self.planner_errors = 0

    def _build(self) -> None:
        self.minjerk = MinJerkPlanner.from_config(self.cfg)
        old = getattr(self, "planner", None)
        self.planner = SwingPlanner.from_config(self.cfg)
        if old is not None:
            # live tuning must neither reset the counters nor forget the swing in progress
            self.planner.qp_failures, self.planner.soft_count = old.qp_failures, old.soft_count
            self.planner.reference, self.planner.knee, self.planner.ankle = old.reference, old.knee, old.ankle
            self.planner._last_t, self.planner._duration = old._last_t, old._duration
        self.period = 1.0 / self.cfg["planner.rate_hz"]

    def on_params(self, changed: dict) -> None:
        self._build()

    def counters(self) -> dict[str, float]:
        c = np.asarray(self.cycle_ms) if self.cycle_ms else np.zeros(1)
        return {"cycle_p50_ms": float(np.median(c)), "cycle_p99_ms": float(np.percentile(c, 99)),
                "qp_failures": self.planner.qp_failures, "soft": self.planner.soft_count,
                "fallbacks": self.fallbacks, "stale_pose": self.stale, "plans": self.published,
                "planner_errors": self.planner_errors}

    # ------------------------------------------------------------ inputs
    def on_estimate(self, b: EstimateBatch) -> None:
        for m in b.samples:
            self._pose(m.t, m.thigh_angle_deg, m.hip_height_m)
        if b.samples:
            m = b.samples[-1]
            self._joints(Joints(t=m.t, knee_deg=m.knee_deg, knee_vel_dps=m.knee_vel_dps, ankle_deg=m.ankle_deg,
                                ankle_vel_dps=m.ankle_vel_dps))
            self._clock(b.t)

    def on_truth(self, b: TruthBatch) -> None:
        for m in b.samples:
            self._pose(m.t, m.thigh_angle_deg, m.hip_height_m)
        if b.samples:
            self._clock(b.t)

    def on_sensors(self, b: SensorBatch) -> None:
        if b.frames:
            f = b.frames[-1]
            self._joints(Joints(t=f.t, knee_deg=f.knee_deg, knee_vel_dps=f.knee_vel_dps, ankle_deg=f.ankle_deg,
                                ankle_vel_dps=f.ankle_vel_dps))
            if b.t - self.pose_t > self.cfg["planner.pose_max_age_s"]:
                self._clock(b.t)          # no pose stream: cycles go on, and fall back

    def _pose(self, t: float, thigh_deg: float, hip_m: float) -> None:
        if math.isfinite(t) and math.isfinite(thigh_deg) and math.isfinite(hip_m) and t >= self.pose_t:
            self.pose_t, self.pose_thigh, self.pose_hip = t, thigh_deg * RAD, hip_m
            self.hip_hist.append((t, hip_m))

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

    def on_forecast(self, msg: PredictHip) -> None:
        self.forecast = msg

    def on_event(self, ev: GaitEvent) -> None:
        if ev.kind == "toe_off":
            prev_stance = ev.t - self.t_stance_start if math.isfinite(self.t_stance_start) else None
            self.in_swing = True
            self.swing = ev.swing
            self.controller = ev.controller
            self.t_toe_off = ev.t
            self.duration = self.minjerk.swing_duration(prev_stance)
            if self.controller == "reactive":
                self.duration = self.reactive_duration(self.duration)
            self.forecast = None
            self.fallback_plan = None
            self.last_cycle_t = -math.inf
            ks, as_ = self._joint_state()
            self.baseline = self.minjerk.plan(self.duration, ks[0], ks[1], as_[0], as_[1])
            if self.controller == "reactive":
                self.planner.start_swing(self.duration, ks + (0.0,), as_ + (0.0,))
            if self.controller != "none":
                self._publish(ev.t, 0.0, self.baseline.knee, self.baseline.ankle, "minjerk", 0.0)
                # cycles on the poses' 10 ms grid: the first comes with the next batch, within a period
                self.last_cycle_t = math.floor(ev.t / self.period + 1e-6) * self.period
            self.set_state("ok", "")
        elif ev.kind in ("heel_strike", "toe_strike"):
            if self.in_swing and ev.kind == "heel_strike" and math.isfinite(self.t_toe_off):
                # only normal landings: a toe strike ends the swing early by definition
                self.swing_history.append(ev.t - self.t_toe_off)
            self.in_swing = False
            self.t_stance_start = ev.t

    def reactive_duration(self, stance_rule_s: float) -> float:
        """Swing duration for a reactive swing.

        The thesis rule (60% of the previous stance) is kept for the baseline.  For the
        reactive planner the median of the last heel-strike swing durations is the
        better predictor: in closed-loop runs the stance rule was uncorrelated with the
        actual landing time (r ≈ 0.0 over 100 swings), and a trip lengthens the next
        stance, so the rule plans the following swing too long and the knee is still
        flexed at landing (a toe strike).  Falls back to the rule until 3 swings are known.
        Default since the planner starts from the plan in force (closed loop, seed 1, truth
        pose, 3 min, alternating: 9 → 6 tripped swings of 92).
        """
        if self.cfg["planner.swing_duration"] != "recent_swings" or len(self.swing_history) < 3:
            return stance_rule_s
        mp = self.minjerk.p
        return float(np.clip(np.median(self.swing_history), mp.min_swing_s, mp.max_swing_s))

    def _joint_state(self) -> tuple[tuple[float, float], tuple[float, float]]:
        j = self.joints
        if j is None:
            mp = self.minjerk.p
            return (mp.knee_final, 0.0), (mp.ankle_final, 0.0)
        vals = (j.knee_deg * RAD, j.knee_vel_dps * RAD, j.ankle_deg * RAD, j.ankle_vel_dps * RAD)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"non-finite joint reading at t = {j.t}")
        return (vals[0], vals[1]), (vals[2], vals[3])

    def _joints(self, j: Joints) -> None:
        """The newest finite encoder reading (from whichever stream has the newer one)."""
        if (self.joints is None or j.t >= self.joints.t) and all(
                math.isfinite(v) for v in (j.t, j.knee_deg, j.knee_vel_dps, j.ankle_deg, j.ankle_vel_dps)):
            self.joints = j

    def _clock(self, t: float) -> None:
        """Rig time ``t`` has come: one cycle per planner period in swing."""
        if not self.in_swing or self.controller == "none" or self.baseline is None:
            return
        if t - self.last_cycle_t < self.period - 1e-6:
            return
        self.last_cycle_t = t
        self.cycle(t)

    # ------------------------------------------------------------ one cycle
    def cycle(self, t: float) -> None:
        st = t - self.t_toe_off
        if self.controller == "minjerk":
            self._publish(t, 0.0, self.baseline.knee, self.baseline.ankle, "minjerk", 0.0)
            return
        ks, as_ = self._joint_state()
        if t - self.pose_t > self.cfg["planner.pose_max_age_s"]:
            self.stale += 1
            self._fallback(t, st, ks, as_, "stale_pose", f"pose {1e3 * (t - self.pose_t):.0f} ms old")
            return
        fc = self.forecast
        if (fc is None or fc.swing != self.swing or t - fc.t > self.cfg["planner.forecast_max_age_s"]
                or not fc.horizon_s):
            self._fallback(t, st, ks, as_, "fallback_minjerk", "no fresh hip forecast")
            return
        try:
            ft, th, sth, zh, szh, prior = self._forecast_arrays(fc, st)
            res = self.planner.plan(st, self.duration, ks, as_, ft, th, sth, zh, szh,
                                    with_bounds=self.cfg["planner.publish_bounds"], height_prior=prior,
                                    height_rate=self.hip_rate())
        except ValueError as e:
            self.planner_errors += 1
            self.last_error = str(e)[:300]
            self._fallback(t, st, ks, as_, "fallback_minjerk", f"planner refused input: {e}")
            return
        self.fallback_plan = None
        self.cycle_ms.append(res.cycle_ms)
        self._publish(t, st, res.knee, res.ankle, res.status, res.cycle_ms)
        if self.cfg["planner.publish_bounds"]:
            b = res.bounds_msg(t, self.swing)
            if b is not None:
                self.bounds_pub.put(b)
        if self.state != "ok" and res.status in ("ok", "soft", "reused"):
            self.set_state("ok", "")

    def _forecast_arrays(self, fc: PredictHip, st: float):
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

    def _fallback(self, t: float, st: float, ks, as_, status: str, why: str) -> None:
        """Minimum jerk from the measured joint state, computed once per fallback episode."""
        self.fallbacks += 1 if self.fallback_plan is None else 0
        if self.fallback_plan is None:
            self.fallback_plan = self.minjerk.replan(st, self.duration, ks, as_)
            # when fresh inputs return, the reactive planner continues from what was commanded
            self.planner.knee, self.planner.ankle = self.fallback_plan.knee, self.fallback_plan.ankle
        self.set_state("fallback", why)
        fp = self.fallback_plan
        self._publish(t, st, fp.knee, fp.ankle, status, 0.0)

    def _publish(self, t: float, st: float, knee, ankle, status: str, solve_ms: float) -> None:
        self.published += 1
        self.pub.put(PlanTrajectory(
            t=t, swing=self.swing, controller=self.controller, status=status,
            knee=knee.to_msg(), ankle=ankle.to_msg(), solve_ms=float(solve_ms), swing_time=st,
            swing_duration_s=float(self.duration), qp_failures=int(self.planner.qp_failures),
            fallbacks=int(self.fallbacks), sensor_t=self.joints.t if self.joints is not None else t,
            mode=self.planner.p.mode if self.controller == "reactive" else "minjerk"))
