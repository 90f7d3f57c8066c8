"""Message-level driver of :class:`LegEKF`: assembles each 1 kHz sample set and steps the filter.

Used by the service (:mod:`services.estimation.node`) and by the offline
re-estimation (:mod:`services.estimation.offline`), so both treat a recording
identically.  Pure: no bus, no clock (the step time it measures is reported,
never used).

The rig publishes ``sensors/imu``, ``sensors/lidar``, ``sensors/joints`` and
``sensors/load`` with the same ``t``, in that order.  A set is stepped when its
load sample arrives; a set whose load (or LIDAR, or joints) never came is
stepped when the next IMU sample starts a new set, with what it has: a missing
LIDAR skips that update, missing joints reuse the last encoder values, a
missing load keeps the previous phase.

Stance (eqs. 12, 15, 18) comes from the load cell, |F_z| with hysteresis, as a
prosthesis controller would (``ekf.stance_source = "load"``), or from
``gait/events`` (``"events"``: heel/toe strike starts stance, toe-off ends it).
"""
from __future__ import annotations

import math
import time
from collections import deque
from typing import Mapping

import numpy as np

from schemas.messages import EstimateLeg, GaitEvent, Imu, Joints, Lidar, Load
from services.common.leg_model import LegModel
from services.estimation.ekf import EKFParams, Estimate, LegEKF, StanceDetector, ekf_leg_params

RAD = math.pi / 180.0
DEG = 180.0 / math.pi


def to_message(e: Estimate, sensor_t: float) -> EstimateLeg:
    """The ``estimate/leg`` message of one step (degrees, lists)."""
    p = e.points
    return EstimateLeg(
        t=sensor_t, q=e.q.tolist(), p=e.p.tolist(), v=e.v.tolist(),
        hip=list(p["hip"]), knee=list(p["knee"]), ankle=list(p["ankle"]), heel=list(p["heel"]), toe=list(p["toe"]),
        thigh_angle_deg=e.thigh_angle * DEG, hip_height_m=e.hip_height, cov_diag=e.cov_diag.tolist(),
        phase="stance" if e.stance else "swing", knee_deg=e.knee * DEG, ankle_deg=e.ankle * DEG,
        lidar_used=e.lidar_used, sensor_t=sensor_t)


class _Set:
    __slots__ = ("t", "imu", "lidar", "joints", "load")

    def __init__(self, t: float, imu: Imu):
        self.t, self.imu, self.lidar, self.joints, self.load = t, imu, None, None, None


class EstimationRunner:
    """Feeds sensor messages to a :class:`LegEKF`; each completed sample set yields an EstimateLeg."""

    def __init__(self, cfg: Mapping[str, object]):
        self.model = LegModel(ekf_leg_params(cfg))
        self.ekf = LegEKF(self.model, EKFParams.from_config(cfg))
        self.detector = StanceDetector(float(cfg["ekf.load_on_n"]), float(cfg["ekf.load_off_n"]))
        self.stance_source = str(cfg["ekf.stance_source"])
        self.event_stance = False
        self.pending: _Set | None = None
        self.stale_dropped = 0          # samples older than the set being assembled
        self.incomplete = 0             # sets stepped without their load sample
        self.missing_lidar = 0
        self.missing_joints = 0
        self.step_us: deque[float] = deque(maxlen=2000)
        self._last_joints: Joints | None = None

    def set_config(self, cfg: Mapping[str, object]) -> None:
        """Live tuning of the ``ekf.*`` keys (noise, gates, LIDAR switch, load thresholds)."""
        self.ekf.set_params(EKFParams.from_config(cfg))
        on, off = float(cfg["ekf.load_on_n"]), float(cfg["ekf.load_off_n"])
        if off <= on:
            self.detector.on_n, self.detector.off_n = on, off

    # -- inputs
    def on_imu(self, m: Imu) -> EstimateLeg | None:
        out = None
        if self.pending is not None:
            if m.t <= self.pending.t:
                self.stale_dropped += 1
                return None
            out = self._step(self.pending)
        self.pending = _Set(m.t, m)
        return out

    def _attach(self, m, slot: str) -> None:
        p = self.pending
        if p is not None and m.t == p.t:
            setattr(p, slot, m)
        else:
            self.stale_dropped += 1

    def on_lidar(self, m: Lidar) -> None:
        self._attach(m, "lidar")

    def on_joints(self, m: Joints) -> None:
        self._attach(m, "joints")

    def on_load(self, m: Load) -> EstimateLeg | None:
        p = self.pending
        if p is None or m.t != p.t:
            self.stale_dropped += 1
            return None
        p.load = m
        self.pending = None
        return self._step(p)

    def on_event(self, m: GaitEvent) -> None:
        if m.kind in ("heel_strike", "toe_strike"):
            self.event_stance = True
        elif m.kind == "toe_off":
            self.event_stance = False

    def flush(self) -> EstimateLeg | None:
        """Step a set still being assembled (end of a recording)."""
        p, self.pending = self.pending, None
        return self._step(p) if p is not None else None

    # -- one step
    def _step(self, s: _Set) -> EstimateLeg:
        if s.load is None:
            self.incomplete += 1
            stance_load = self.detector.stance
        else:
            f = s.load.force_n
            stance_load = self.detector.update(float(f[2]) if len(f) == 3 else math.nan)
        stance = self.event_stance if self.stance_source == "events" else stance_load
        j = s.joints
        if j is None:
            self.missing_joints += 1
            j = self._last_joints
        else:
            self._last_joints = j
        knee = j.knee_deg * RAD if j is not None else math.nan
        ankle = j.ankle_deg * RAD if j is not None else math.nan
        if s.lidar is None:
            self.missing_lidar += 1
            rng, valid = None, False
        else:
            rng, valid = s.lidar.range_m, bool(s.lidar.valid)
        imu = s.imu
        t0 = time.perf_counter()
        e = self.ekf.step(s.t, imu.gyro, imu.accel, knee, ankle, rng, valid, stance, bool(imu.saturated))
        self.step_us.append((time.perf_counter() - t0) * 1e6)
        return to_message(e, s.t)

    # -- status
    def counters(self) -> dict[str, float]:
        c = {f"ekf.{k}": float(v) for k, v in self.ekf.counters.items()}
        if self.step_us:
            a = np.fromiter(self.step_us, float)
            c["step_us_p50"] = float(np.percentile(a, 50))
            c["step_us_p99"] = float(np.percentile(a, 99))
        c["diverged"] = float(self.ekf.diverged)
        c["stale_dropped"] = float(self.stale_dropped)
        c["incomplete_sets"] = float(self.incomplete)
        c["missing_lidar"] = float(self.missing_lidar)
        c["missing_joints"] = float(self.missing_joints)
        return c
