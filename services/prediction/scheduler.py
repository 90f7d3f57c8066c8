"""When to forecast, on what, and how far: the prediction service's logic without any I/O.

Rig time only.  A swing starts at ``toe_off`` and ends at ``heel_strike`` /
``toe_strike`` (gait events; while none has ever been seen, the pose's
``phase`` changes stand in).  In swing, the first pose at or after each 10 ms
tick of rig time is a conditioning sample (100 Hz), and each one triggers a
forecast over the planner's horizon.  The ticks lie on the rig's 10 ms grid, not
counted from toe-off, because the poses arrive in batches on that grid: the
sample on a tick is then the newest of its batch, and the forecast is conditioned
on the freshest pose (the GP conditions on the samples' swing times, whatever
their phase).  Each forecast spans ``horizon_samples`` times from now to the
expected end of swing, 60 % of the previous stance (the planner's own rule,
:meth:`MinJerkPlanner.swing_duration`), and at least ``min_horizon_s`` ahead
once the swing outlasts that.

Degraded inputs are said, never hidden:

* fewer than ``max_conditioning`` samples so far: forecast from fewer, ``note``;
* a pose gap longer than ``stale_after_ms`` (rig time) before this sample, a
  gap that long inside the conditioning window, or a pose built on sensor data
  older than that (``sensor_t``): ``stale = True`` and ``note`` says which.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from schemas.messages import PredictHip
from schemas.resolution import quantise_msg
from services.common.knobs import Configurable, knob
from services.prediction.hip_predictor import MAX_CONDITIONING, Forecast, HipPredictor

DEG = 180.0 / math.pi


def _at_most_max_conditioning(n) -> int:
    return min(int(n), MAX_CONDITIONING)


def _ms_to_s(ms) -> float:
    return float(ms) / 1e3


@dataclass
class SchedulerParams(Configurable):
    """When and on what the predictor forecasts (keys ``gp.*``, ``services/prediction/params.py``)."""

    rate_hz: float = knob("gp.condition_rate_hz")
    max_conditioning: int = knob("gp.max_conditioning", _at_most_max_conditioning)
    horizon_samples: int = knob("gp.horizon_samples")
    min_horizon_s: float = knob("gp.min_horizon_s")
    stale_after_s: float = knob("gp.stale_after_ms", _ms_to_s)


@dataclass
class Output:
    """One forecast, ready for ``predict/hip``."""
    t: float                 # rig time of the newest conditioning sample
    swing: int
    swing_time: float
    forecast: Forecast
    cond_t_s: np.ndarray
    cond_thigh_rad: np.ndarray
    cond_height_m: np.ndarray
    stale: bool
    note: str
    sensor_t: float

    def to_message(self, extra_note: str = "") -> PredictHip:
        """The ``predict/hip`` message (degrees, lists)."""
        f = self.forecast
        note = "; ".join(x for x in (self.note, extra_note) if x)
        # at the table's resolution (schemas/resolution.py): 0.01 mm, 0.001°, 1 µs
        return quantise_msg(PredictHip(
            t=self.t, swing_time=self.swing_time, horizon_s=f.t_s.tolist(),
            thigh_angle_deg=(f.thigh_mean * DEG).tolist(), thigh_angle_std=(f.thigh_std * DEG).tolist(),
            hip_height_m=f.height_mean.tolist(), hip_height_std=f.height_std.tolist(), swing=self.swing,
            n_conditioning=f.n_conditioning, cond_time_s=self.cond_t_s.tolist(),
            cond_thigh_angle_deg=(self.cond_thigh_rad * DEG).tolist(), cond_hip_height_m=self.cond_height_m.tolist(),
            stale=self.stale, note=note, sensor_t=self.sensor_t,
            hip_height_prior_m=f.height_prior.tolist() if f.height_prior is not None else []))


class ForecastScheduler:
    def __init__(self, predictor: HipPredictor, params: SchedulerParams, swing_duration):
        """``swing_duration(prev_stance_s | None) -> s``: the planner's expected swing duration."""
        self.pred = predictor
        self.p = params
        self.swing_duration = swing_duration
        self.in_swing = False
        self.swing = -1
        self.t_toe_off = math.nan
        self.t_stance = math.nan          # start of the last stance (the last strike)
        self.duration = math.nan
        self.next_tick = math.inf
        self.events_seen = False
        self.last_phase = ""
        self.last_pose_t = -math.inf
        self.buf: deque = deque(maxlen=MAX_CONDITIONING)
        # counters
        self.forecasts = 0
        self.stale_count = 0
        self.out_of_order = 0
        self.missed_ticks = 0

    # ------------------------------------------------------------ gait
    def event(self, kind: str, t: float, swing: int) -> None:
        self.events_seen = True
        self._event(kind, t, swing)

    def _event(self, kind: str, t: float, swing: int) -> None:
        if kind == "toe_off":
            prev = t - self.t_stance if math.isfinite(self.t_stance) else None
            self.in_swing = True
            self.swing = swing
            self.t_toe_off = t
            self.duration = float(self.swing_duration(prev))
            self.next_tick = math.ceil(t * self.p.rate_hz - 1e-6) / self.p.rate_hz
            self.buf.clear()
        elif kind in ("heel_strike", "toe_strike"):
            if self.in_swing or not math.isfinite(self.t_stance) or t > self.t_stance:
                self.t_stance = t
            self.in_swing = False
            self.next_tick = math.inf

    def reset_conditioning(self) -> None:
        """Drop the samples so far (e.g. when the pose source changes mid-swing)."""
        self.buf.clear()

    # ------------------------------------------------------------ poses
    def pose(self, t: float, thigh_rad: float, height_m: float, sensor_t: float = 0.0,
             phase: str = "") -> Output | None:
        if not (math.isfinite(t) and math.isfinite(thigh_rad) and math.isfinite(height_m)):
            return None
        if t <= self.last_pose_t:
            self.out_of_order += 1
            return None
        gap = t - self.last_pose_t
        self.last_pose_t = t
        if not self.events_seen and phase and phase != self.last_phase:
            # no gait events on the bus: the estimator's (or the sim's) phase marks the swing
            if self.last_phase:
                if phase == "swing":
                    self._event("toe_off", t, self.swing + 1)
                elif phase == "stance":
                    self._event("heel_strike", t, self.swing)
            self.last_phase = phase
        if not self.in_swing or t < self.next_tick - 1e-9:
            return None
        rate = self.p.rate_hz
        k = math.floor(t * rate + 1e-6)
        skipped = k - round(self.next_tick * rate)
        if skipped > 0:
            self.missed_ticks += skipped
        self.next_tick = (k + 1) / rate
        st = t - self.t_toe_off
        self.buf.append((st, thigh_rad, height_m))
        return self._forecast(t, st, gap, sensor_t)

    def _forecast(self, t: float, st: float, gap: float, sensor_t: float) -> Output:
        p = self.p
        n = min(len(self.buf), p.max_conditioning)
        cond = np.array(list(self.buf)[-n:])
        end = max(self.duration, st + p.min_horizon_s)
        horizon = st + (end - st) * np.arange(1, p.horizon_samples + 1) / p.horizon_samples
        f = self.pred.forecast(cond[:, 0], cond[:, 1], cond[:, 2], horizon)
        notes = []
        if n < p.max_conditioning:
            notes.append(f"conditioned on {n} of {p.max_conditioning} samples (early swing)")
        stale = False
        if math.isfinite(gap) and gap > p.stale_after_s:
            stale = True
            notes.append(f"stale: pose gap {1e3 * gap:.0f} ms before this sample")
        elif n > 1:
            worst = float(np.max(np.diff(cond[:, 0])))
            if worst > 1.0 / p.rate_hz + p.stale_after_s:
                stale = True
                notes.append(f"stale: {1e3 * worst:.0f} ms gap inside the conditioning window")
        if sensor_t > 0 and t - sensor_t > p.stale_after_s:
            stale = True
            notes.append(f"stale: pose built on sensor data {1e3 * (t - sensor_t):.0f} ms old")
        self.forecasts += 1
        self.stale_count += stale
        return Output(t, self.swing, st, f, cond[:, 0], cond[:, 1], cond[:, 2], stale, "; ".join(notes),
                      sensor_t if sensor_t > 0 else t)
