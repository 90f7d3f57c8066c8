"""The prediction service: a thin shell around :class:`HipPredictor` and :class:`ForecastScheduler`.

Message-driven, in rig time:

* ``gait/events`` delimit swings (toe-off to strike); the stance before a
  swing sets its expected duration, as the planner computes it;
* ``estimate/batch`` brings the poses (``estimate/leg`` samples, 10 per batch
  at 100 Hz, each taken in turn).  ``truth/batch`` stands in only while no
  estimate has been seen (``gp.pose_source = auto``), or always with
  ``gp.pose_source = truth`` (sim only);
* in swing, every 10 ms of pose time, ``predict/hip`` goes out (eq. 26 on the
  last ≤ 10 samples), with ``stale`` / ``note`` when the inputs are degraded.

Without a model (``gp.model_path`` empty, or a file that does not load) the
service runs, says so in its state, and publishes nothing.  A forecast that is
not finite is never published.
"""
from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from schemas.messages import EstimateBatch, EstimateLeg, GaitEvent, TruthBatch, TruthLeg
from services.common.errors import UserError
from services.common.runtime import Node
from services.prediction import model_file
from services.prediction.scheduler import ForecastScheduler, SchedulerParams

RAD = math.pi / 180.0
DEG = 180.0 / math.pi


def _swing_duration_rule(cfg):
    """The planner's expected swing duration (60 % of the previous stance), from its own keys: the
    forecast must span the swing the planner plans."""
    from services.planning.minjerk import MinJerkPlanner

    return MinJerkPlanner.from_config(cfg).swing_duration


class PredictionNode(Node):
    name = "prediction"
    tick_hz = None

    def setup(self) -> None:
        self.pub = self.publisher("predict/hip")
        self.sched: ForecastScheduler | None = None
        self.published = 0
        self.dropped_nonfinite = 0
        self.truth_used = 0
        self.seen_estimate = False
        self.compute_us: deque[float] = deque(maxlen=1000)
        self._load_model()
        self.subscribe("gait/events", self.on_event)
        src = self.cfg["gp.pose_source"]
        if src in ("auto", "estimate"):
            self.subscribe("estimate/batch", self.on_estimate_batch)
        if src in ("auto", "truth"):
            self.subscribe("truth/batch", self.on_truth_batch)

    def _load_model(self) -> None:
        path = self.cfg["gp.model_path"]
        if not path:
            self.set_state("degraded", "no GP model (gp.model_path is empty): publishing nothing")
            return
        try:
            pred = model_file.load(path)
        except UserError as e:
            self.set_state("error", f"no GP model: {e}")
            return
        self.model = pred
        if abs(pred.rate_hz - self.cfg["gp.condition_rate_hz"]) > 1e-9:
            # the RQ term was fitted on the model's grid; another rate still works, just less well
            self.log.warning("model fitted at %g Hz, conditioning at gp.condition_rate_hz = %g Hz",
                             pred.rate_hz, self.cfg["gp.condition_rate_hz"])
        self.sched = ForecastScheduler(self._floored(), SchedulerParams.from_config(self.cfg),
                                       _swing_duration_rule(self.cfg))
        self.set_state("ok", "")

    def _floored(self):
        return self.model.with_white_floor(self.cfg["gp.min_white_std_deg"] * RAD,
                                           self.cfg["gp.min_white_std_mm"] / 1e3)

    def on_params(self, changed: dict) -> None:
        if self.sched is not None:
            self.sched.p = SchedulerParams.from_config(self.cfg)
            if {"gp.min_white_std_deg", "gp.min_white_std_mm"} & set(changed):
                self.sched.pred = self._floored()

    def counters(self) -> dict[str, float]:
        c = np.asarray(self.compute_us) if self.compute_us else np.zeros(1)
        s = self.sched
        return {"published": self.published, "forecast_p50_us": float(np.median(c)),
                "forecast_p99_us": float(np.percentile(c, 99)),
                "stale": s.stale_count if s else 0, "missed_ticks": s.missed_ticks if s else 0,
                "out_of_order": s.out_of_order if s else 0, "nonfinite_dropped": self.dropped_nonfinite,
                "truth_poses_used": self.truth_used}

    # ------------------------------------------------------------ inputs
    def on_event(self, ev: GaitEvent) -> None:
        if self.sched is not None and math.isfinite(ev.t):
            self.sched.event(ev.kind, ev.t, ev.swing)

    def on_estimate_batch(self, b: EstimateBatch) -> None:
        for m in b.samples:
            self.on_estimate(m)

    def on_truth_batch(self, b: TruthBatch) -> None:
        for m in b.samples:
            self.on_truth(m)

    def on_estimate(self, msg: EstimateLeg) -> None:
        if self.sched is None:
            return
        if not self.seen_estimate:
            self.seen_estimate = True
            self.sched.reset_conditioning()   # never mix truth and estimate samples in one window
            self.sched.last_pose_t = -math.inf
        self._pose(msg.t, msg.thigh_angle_deg, msg.hip_height_m, msg.sensor_t, msg.phase, "")

    def on_truth(self, msg: TruthLeg) -> None:
        if self.sched is None or (self.seen_estimate and self.cfg["gp.pose_source"] == "auto"):
            return
        self.truth_used += 1
        note = "truth/leg stands in for estimate/leg" if self.cfg["gp.pose_source"] == "auto" else ""
        self._pose(msg.t, msg.thigh_angle_deg, msg.hip_height_m, 0.0, msg.phase, note)

    def _pose(self, t, thigh_deg, hip_m, sensor_t, phase, note) -> None:
        c0 = time.perf_counter()   # wall clock for the cost counter only, never for logic
        try:
            out = self.sched.pose(float(t), float(thigh_deg) * RAD, float(hip_m), float(sensor_t or 0.0), phase)
        except ValueError as e:
            self.set_state("degraded", f"forecast refused: {e}")
            return
        if out is None:
            return
        self.compute_us.append(1e6 * (time.perf_counter() - c0))
        if not out.forecast.finite():
            self.dropped_nonfinite += 1
            self.set_state("degraded", "non-finite forecast dropped")
            return
        self.pub.put(out.to_message(note))
        self.published += 1
        if self.state != "ok":
            self.set_state("ok", "")
