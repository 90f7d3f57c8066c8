"""The planning service: a thin shell around :class:`~services.planning.session.PlanningSession`.

Inputs, all in rig time: ``gait/events`` (swings and their controller), ``predict/hip``, and the
pose stream, which is the clock: ``estimate/batch`` (or ``truth/batch`` when
``planner.pose_source = truth``) arrives at 100 Hz with the pose of the tick it was sent on as
its newest sample, and the encoders with it; every planner period in swing one cycle runs on it
and ``plan/trajectory`` (+ ``plan/bounds``) goes out.  ``sensors/batch`` brings the encoders too
(flushed before each gait event, so a toe-off finds the joints of its own tick), and keeps the
clock while no pose comes (a dead or late estimator), so that the stale-pose fallback still goes
out every cycle.  The rules are the session's (swing timing, forecast splice, fallback).
"""
from __future__ import annotations

import time
from collections import deque

import numpy as np

from schemas.messages import EstimateBatch, GaitEvent, Joints, PlanTrajectory, SensorBatch, TruthBatch
from schemas.resolution import quantise_msg
from services.common.runtime import Node
from services.planning.session import Outgoing, PlanningSession


class PlanningNode(Node):
    name = "planning"
    tick_hz = None

    def setup(self) -> None:
        self.pub = self.publisher("plan/trajectory")
        self.bounds_pub = self.publisher("plan/bounds")
        self.session = PlanningSession(self.cfg)
        self.cycle_ms: deque[float] = deque(maxlen=500)
        self.published = 0
        self.subscribe("gait/events", self.on_event)
        self.subscribe("sensors/batch", self.on_sensors)
        self.subscribe("predict/hip", self.on_forecast)
        if self.cfg["planner.pose_source"] == "truth":
            self.subscribe("truth/batch", self.on_poses)
        else:
            self.subscribe("estimate/batch", self.on_poses)

    @property
    def planner(self):
        return self.session.planner

    def on_params(self, changed: dict) -> None:
        self.session.reconfigure(self.cfg)

    def counters(self) -> dict[str, float]:
        c = np.asarray(self.cycle_ms) if self.cycle_ms else np.zeros(1)
        s = self.session
        return {"cycle_p50_ms": float(np.median(c)), "cycle_p99_ms": float(np.percentile(c, 99)),
                "qp_failures": s.planner.qp_failures, "soft": s.planner.soft_count,
                "fallbacks": s.fallbacks, "stale_pose": s.stale, "plans": self.published,
                "planner_errors": s.planner_errors, "forecast_waits_run_out": s.waited_out,
                "forecast_waits_timed_out": s.waits_timed_out}

    # ------------------------------------------------------------ inputs
    def on_poses(self, b: EstimateBatch | TruthBatch) -> None:
        s = self.session
        for m in b.samples:
            s.pose(m.t, m.thigh_angle_deg, m.hip_height_m)
        if not b.samples:
            return
        m = b.samples[-1]
        if isinstance(b, EstimateBatch):         # the encoders the estimate was made with
            s.joints(Joints(t=m.t, knee_deg=m.knee_deg, knee_vel_dps=m.knee_vel_dps, ankle_deg=m.ankle_deg,
                            ankle_vel_dps=m.ankle_vel_dps))
        self._tick(b.t)

    def on_sensors(self, b: SensorBatch) -> None:
        if not b.frames:
            return
        f = b.frames[-1]
        self.session.joints(Joints(t=f.t, knee_deg=f.knee_deg, knee_vel_dps=f.knee_vel_dps, ankle_deg=f.ankle_deg,
                                   ankle_vel_dps=f.ankle_vel_dps))
        if self.session.pose_age(b.t) > self.cfg["planner.pose_max_age_s"]:
            self._tick(b.t)              # no pose stream: cycles go on, and fall back

    def on_forecast(self, fc) -> None:
        out = self.session.forecast(fc, with_bounds=self.cfg["planner.publish_bounds"])
        if out is not None:
            self._done(out)

    def on_event(self, ev: GaitEvent) -> None:
        out = self.session.event(ev)
        if out is not None:
            self._publish(out)
            self.set_state("ok", "")

    def _tick(self, t: float) -> None:
        for out in self.session.clock(t, with_bounds=self.cfg["planner.publish_bounds"], now=time.monotonic()):
            self._done(out)

    # the runtime calls on_wake once wake_at() has come (the bounded forecast wait, planner.forecast_wait_ms)
    def wake_at(self) -> float | None:
        return self.session.wake_at()

    def on_wake(self) -> None:
        out = self.session.expire(time.monotonic(), with_bounds=self.cfg["planner.publish_bounds"])
        if out is not None:
            self._done(out)

    def _done(self, out: Outgoing) -> None:
        """A cycle's plan: publish it (and its bounds), count it, say the state it implies."""
        s = self.session
        if out.result is not None:
            self.cycle_ms.append(out.solve_ms)
        elif out.why.startswith("planner refused"):
            self.last_error = out.why[:300]
        self._publish(out)
        if out.result is not None and self.cfg["planner.publish_bounds"]:
            b = out.result.bounds_msg(out.t, s.swing)
            if b is not None:
                self.bounds_pub.put(quantise_msg(b))
        if out.state == "fallback":
            self.set_state("fallback", out.why)
        elif self.state != "ok" and out.status in ("ok", "soft", "reused"):
            self.set_state("ok", "")

    def _publish(self, o: Outgoing) -> None:
        s = self.session
        self.published += 1
        j = s.joints_msg
        # at the table's resolution (schemas/resolution.py): coefficients 1e-4°, times 1 µs
        self.pub.put(quantise_msg(PlanTrajectory(
            t=o.t, swing=s.swing, controller=s.controller, status=o.status, knee=o.knee.to_msg(),
            ankle=o.ankle.to_msg(), solve_ms=float(o.solve_ms), swing_time=o.swing_time,
            swing_duration_s=float(s.duration), qp_failures=int(s.planner.qp_failures), fallbacks=int(s.fallbacks),
            sensor_t=j.t if j is not None else o.t,
            mode=s.planner.p.mode if s.controller == "reactive" else "minjerk", forecast_age_s=o.forecast_age_s)))
