"""Message-level driver of :class:`LegEKF`: steps the filter on each 1 kHz sample set.

The live lab sends a tick's sensors as one frame (in ``sensors/batch``; :meth:`EstimationRunner.on_frame`:
complete by construction, stepped at once).  Recordings made before frames, and anything
that sends the four v1 sensor topics, go through the set assembly below.

Used by the service (:mod:`services.estimation.node`) and by the offline
re-estimation (:mod:`services.estimation.offline`), so both treat a recording
identically.  Pure: no bus, no clock (the step time it measures is reported,
never used).

The rig publishes ``sensors/imu``, ``sensors/lidar``, ``sensors/joints`` and
``sensors/load`` with the same ``t``.  A set is stepped when all four are in; a
set that stays incomplete is stepped, with what it has, once newer sets fill
the assembly window: a missing LIDAR skips that update, missing joints reuse
the last encoder values, a missing load keeps the previous phase, and a set
without its IMU sample is dropped (counted).

While the caller says more input is already queued (``hold=True``: the service
is behind, e.g. after a CPU stall), an incomplete set is not forced out by the
window: the messages it misses are most likely in that queue (Zenoh delivers the
four topics on its own threads, and a busy service lets their order drift by far
more than the window), so the sets wait and are then stepped in one batch, in
time order.  ``max_pending`` sets (1 s of rig time) bound that wait.

Stance (eqs. 12, 15, 18) comes from the load cell, |F_z| with hysteresis, as a
prosthesis controller would (``ekf.stance_source = "load"``), or from
``gait/events`` (``"events"``: heel/toe strike starts stance, toe-off ends it).
"""
from __future__ import annotations

import heapq
import math
import time
from collections import deque
from typing import Mapping

import numpy as np

from schemas.messages import EstimateLeg, GaitEvent, Imu, Joints, Lidar, Load, SensorFrame
from schemas.resolution import quantise_msg, res, rnd_sig_array
from services.common.leg_model import LegModel
from services.estimation import kernel_layout as K
from services.estimation.compiled import frame_row, make_ekf
from services.estimation.ekf import EKFParams, Estimate, StanceDetector, ekf_leg_params

RAD = math.pi / 180.0
DEG = 180.0 / math.pi


def to_message_plain(e: Estimate, sensor_t: float, knee_vel_dps: float = 0.0,
                     ankle_vel_dps: float = 0.0) -> EstimateLeg:
    """The reference form of :func:`to_message`: the message at full precision, then every field put
    on its grid by the table (``schemas.resolution.quantise_msg``)."""
    p = e.points
    return quantise_msg(EstimateLeg(
        t=sensor_t, q=e.q.tolist(), p=e.p.tolist(), v=e.v.tolist(),
        hip=[*p["hip"]], knee=[*p["knee"]], ankle=[*p["ankle"]], heel=[*p["heel"]], toe=[*p["toe"]],
        thigh_angle_deg=e.thigh_angle * DEG, hip_height_m=e.hip_height, cov_diag=e.cov_diag.tolist(),
        phase="stance" if e.stance else "swing", knee_deg=e.knee * DEG, ankle_deg=e.ankle * DEG,
        lidar_used=e.lidar_used, sensor_t=sensor_t, knee_vel_dps=float(knee_vel_dps),
        ankle_vel_dps=float(ankle_vel_dps)))


# One vector of every rounded value but the covariance, and its 10^decimals (schemas/resolution.py):
# q (est_quat), p (est_position), v (est_velocity), the five points (est_position), thigh angle and
# encoder angles (est_angle), hip height (est_position), encoder rates (encoder_velocity), the times.
_D = {k: 10.0 ** res(k).decimals for k in ("est_quat", "est_position", "est_velocity", "est_angle",
                                           "encoder_velocity", "time")}
_SCALE = np.array([_D["est_quat"]] * 4 + [_D["est_position"]] * 3 + [_D["est_velocity"]] * 3
                  + [_D["est_position"]] * 15 + [_D["est_angle"], _D["est_position"], _D["est_angle"],
                                                 _D["est_angle"], _D["encoder_velocity"], _D["encoder_velocity"],
                                                 _D["time"]])
_SIG = res("est_cov").sig
_rint, _array = np.rint, np.array


def to_message(e: Estimate, sensor_t: float, knee_vel_dps: float = 0.0, ankle_vel_dps: float = 0.0) -> EstimateLeg:
    """The ``estimate/leg`` message of one step (degrees, lists, at the table's resolution); the encoder
    velocities pass through.  Rounds in one vector (``rint(a · 10^d) / 10^d``): the same doubles as
    :func:`to_message_plain`, at a fraction of its cost on this 1 kHz path."""
    p = e.points
    a = e.q.tolist() + e.p.tolist() + e.v.tolist()
    a += (*p["hip"], *p["knee"], *p["ankle"], *p["heel"], *p["toe"], e.thigh_angle * DEG, e.hip_height,
          e.knee * DEG, e.ankle * DEG, knee_vel_dps, ankle_vel_dps, sensor_t)
    v = (_rint(_array(a) * _SCALE) / _SCALE).tolist()
    return EstimateLeg(
        t=v[31], q=v[0:4], p=v[4:7], v=v[7:10], hip=v[10:13], knee=v[13:16], ankle=v[16:19], heel=v[19:22],
        toe=v[22:25], thigh_angle_deg=v[25], hip_height_m=v[26], cov_diag=rnd_sig_array(e.cov_diag, _SIG),
        phase="stance" if e.stance else "swing", knee_deg=v[27], ankle_deg=v[28],
        lidar_used=e.lidar_used, sensor_t=v[31], knee_vel_dps=v[29], ankle_vel_dps=v[30])


def _leg_message(o: list, f: SensorFrame) -> EstimateLeg:
    """:func:`to_message` of one row of the compiled kernel's output (as a list) for frame ``f``, at full
    precision (the reference of :func:`_leg_messages`)."""
    def pt(k):
        return o[K.O_PTS + 3 * k:K.O_PTS + 3 * k + 3]
    return EstimateLeg(
        t=f.t, q=o[0:4], p=o[4:7], v=o[7:10], hip=pt(4), knee=pt(0), ankle=pt(1), heel=pt(2), toe=pt(3),
        thigh_angle_deg=o[K.O_THIGH] * DEG, hip_height_m=o[K.O_HIP_H], cov_diag=o[K.O_COV:K.O_COV + K.N],
        phase="stance" if o[K.O_STANCE] else "swing", knee_deg=o[K.O_KNEE] * DEG, ankle_deg=o[K.O_ANKLE] * DEG,
        lidar_used=bool(o[K.O_LIDAR_USED]), sensor_t=f.t, knee_vel_dps=float(f.knee_vel_dps),
        ankle_vel_dps=float(f.ankle_vel_dps))


def _row_scale() -> np.ndarray:
    """10^decimals per column of the kernel's output row (1 where a column is not rounded here)."""
    sc = np.ones(K.NO)
    sc[0:4] = _D["est_quat"]
    sc[4:7] = _D["est_position"]
    sc[7:10] = _D["est_velocity"]
    sc[K.O_PTS:K.O_PTS + 15] = _D["est_position"]
    sc[[K.O_THIGH, K.O_KNEE, K.O_ANKLE]] = _D["est_angle"]
    sc[K.O_HIP_H] = _D["est_position"]
    return sc


_ROW_SCALE = _row_scale()


def _leg_messages(out: np.ndarray, frames) -> list[EstimateLeg]:
    """The messages of a batch of kernel output rows at the table's resolution (schemas/resolution.py),
    rounded as one array: the same messages as :func:`_leg_message` put through ``quantise_msg``."""
    a = out.copy()
    a[:, [K.O_THIGH, K.O_KNEE, K.O_ANKLE]] *= DEG
    rounded = (np.rint(a * _ROW_SCALE) / _ROW_SCALE).tolist()
    cov = out[:, K.O_COV:K.O_COV + K.N]
    pv = _D["encoder_velocity"]
    msgs = []
    for o, c, f in zip(rounded, cov, frames):
        def pt(k):
            return o[K.O_PTS + 3 * k:K.O_PTS + 3 * k + 3]
        t = round(f.t * _D["time"]) / _D["time"]
        msgs.append(EstimateLeg(
            t=t, q=o[0:4], p=o[4:7], v=o[7:10], hip=pt(4), knee=pt(0), ankle=pt(1), heel=pt(2), toe=pt(3),
            thigh_angle_deg=o[K.O_THIGH], hip_height_m=o[K.O_HIP_H], cov_diag=rnd_sig_array(c, _SIG),
            phase="stance" if o[K.O_STANCE] else "swing", knee_deg=o[K.O_KNEE], ankle_deg=o[K.O_ANKLE],
            lidar_used=bool(o[K.O_LIDAR_USED]), sensor_t=t, knee_vel_dps=round(float(f.knee_vel_dps) * pv) / pv,
            ankle_vel_dps=round(float(f.ankle_vel_dps) * pv) / pv))
    return msgs


class _Set:
    __slots__ = ("t", "imu", "lidar", "joints", "load")

    def __init__(self, t: float):
        self.t, self.imu, self.lidar, self.joints, self.load = t, None, None, None, None

    def complete(self) -> bool:
        return self.imu is not None and self.lidar is not None and self.joints is not None and self.load is not None


_SLOT = {Imu: "imu", Lidar: "lidar", Joints: "joints", Load: "load"}


class EstimationRunner:
    """Feeds sensor messages to a :class:`LegEKF`; each completed sample set yields an EstimateLeg.

    Over Zenoh the four topics of one sample need not arrive in order, so sets are assembled by
    ``t`` in a short window (``window`` sets, 10 ms of rig time): a set is stepped as soon as it is
    complete, or when it is the oldest and the window is full (then with what it has) — unless the
    message came with ``hold=True`` (more input already queued), when only ``max_pending`` forces it.
    Sets are stepped in time order; a message for a sample already stepped is counted in ``stale_dropped``.
    """

    def __init__(self, cfg: Mapping[str, object], window: int = 10, max_pending: int = 1000):
        self.model = LegModel(ekf_leg_params(cfg))
        self.ekf = make_ekf(self.model, EKFParams.from_config(cfg), str(cfg.get("ekf.kernel", "compiled")))
        self.detector = StanceDetector(float(cfg["ekf.load_on_n"]), float(cfg["ekf.load_off_n"]))
        self.stance_source = str(cfg["ekf.stance_source"])
        self.event_stance = False
        self.window = window
        self.max_pending = max(window, max_pending)
        self.pending: dict[int, _Set] = {}
        self._keys: list[int] = []      # heap of the pending sets' keys (oldest first)
        self.hold_waits = 0             # times an incomplete set past the window waited for queued input
        self.max_pending_seen = 0
        self.last_key = -(1 << 62)      # newest sample stepped (µs)
        self.stale_dropped = 0          # messages for a sample already stepped
        self.incomplete = 0             # sets stepped without their load sample
        self.missing_lidar = 0
        self.missing_joints = 0
        self.missing_imu = 0            # sets dropped: no IMU sample, nothing to predict with
        self.step_us: deque[float] = deque(maxlen=2000)
        self.batch_us: deque[float] = deque(maxlen=500)     # one sensor batch through the kernel (on_frames)
        self._inp = np.zeros((16, K.NI))
        self._out = np.zeros((16, K.NO))
        self._last_joints: Joints | None = None

    def set_config(self, cfg: Mapping[str, object]) -> None:
        """Live tuning of the ``ekf.*`` keys (noise, gates, LIDAR switch, load thresholds)."""
        self.ekf.set_params(EKFParams.from_config(cfg))
        on, off = float(cfg["ekf.load_on_n"]), float(cfg["ekf.load_off_n"])
        if off <= on:
            self.detector.on_n, self.detector.off_n = on, off

    # -- inputs
    def on_message(self, m, hold: bool = False) -> list[EstimateLeg]:
        """Any input message; returns the estimates of the sample sets it completed (often one).

        ``hold``: more input is already queued behind this message, so an incomplete set waits for it
        (up to ``max_pending`` sets) instead of being stepped without it when the window is full.
        """
        slot = _SLOT.get(type(m))
        if slot is None:
            if isinstance(m, GaitEvent):
                self.on_event(m)
            elif isinstance(m, SensorFrame):
                e = self.on_frame(m)
                return [e] if e is not None else []
            return []
        k = int(round(m.t * 1e6))
        if k <= self.last_key:
            self.stale_dropped += 1
            return []
        st = self.pending.get(k)
        if st is None:
            st = self.pending[k] = _Set(m.t)
            heapq.heappush(self._keys, k)
        setattr(st, slot, m)
        if st.imu is None or st.lidar is None or st.joints is None or st.load is None:
            # Still incomplete: the oldest pending set is incomplete too (complete ones are stepped at
            # once), so only the window can force one out.
            n = len(self.pending)
            if n <= self.window:
                return []
            if hold and n <= self.max_pending:
                self.hold_waits += 1
                if n > self.max_pending_seen:
                    self.max_pending_seen = n
                return []
        return self._drain(hold=hold)

    on_imu = on_lidar = on_joints = on_load = on_message

    def on_event(self, m: GaitEvent) -> None:
        if m.kind in ("heel_strike", "toe_strike"):
            self.event_stance = True
        elif m.kind == "toe_off":
            self.event_stance = False

    def _drain(self, flush: bool = False, hold: bool = False) -> list[EstimateLeg]:
        out = []
        pending, keys = self.pending, self._keys
        n = len(pending)
        if n > self.max_pending_seen:
            self.max_pending_seen = n
        while keys:
            k = keys[0]
            st = pending[k]
            if not (flush or st.complete()):
                n = len(pending)
                if n <= self.window:
                    break
                if hold and n <= self.max_pending:
                    self.hold_waits += 1
                    break
            heapq.heappop(keys)
            del pending[k]
            self.last_key = k
            if st.imu is None:
                self.missing_imu += 1
                continue
            out.append(self._step(st))
        return out

    def flush(self) -> list[EstimateLeg]:
        """Step every set still being assembled (end of a recording)."""
        return self._drain(flush=True)

    # -- one step
    def on_frame(self, f: SensorFrame) -> EstimateLeg | None:
        """One tick's sensors, complete by construction (the live path); None for a frame at or
        before the newest sample already stepped (counted in ``stale_dropped``)."""
        k = int(round(f.t * 1e6))
        if k <= self.last_key:
            self.stale_dropped += 1
            return None
        self.last_key = k
        fz = f.force_n[2] if len(f.force_n) == 3 else math.nan
        return self._step_values(f.t, f.gyro, f.accel, f.saturated, f.knee_deg, f.knee_vel_dps, f.ankle_deg,
                                 f.ankle_vel_dps, f.range_m, bool(f.lidar_valid), fz)

    def on_frames(self, frames) -> list[tuple[EstimateLeg, bool, int]]:
        """A sensor batch's frames (the live path) in one kernel call: for each frame stepped, its estimate, the
        filter's diverged flag after it and the step count then (the service's degraded episodes).  Frames at
        or before the newest sample already stepped are dropped (``stale_dropped``), as in :meth:`on_frame`."""
        ekf = self.ekf
        if not getattr(ekf, "compiled", False):
            out = []
            for f in frames:
                e = self.on_frame(f)
                if e is not None:
                    out.append((e, ekf.diverged, ekf.counters["steps"]))
            return out
        n = len(frames)
        if n > self._inp.shape[0]:
            self._inp = np.zeros((n, K.NI))
            self._out = np.zeros((n, K.NO))
        inp = self._inp
        kept, rows = [], []
        events = self.stance_source == "events"
        for f in frames:
            k = int(round(f.t * 1e6))
            if k <= self.last_key:
                self.stale_dropped += 1
                continue
            self.last_key = k
            fz = f.force_n[2] if len(f.force_n) == 3 else math.nan
            stance_load = self.detector.update(fz)
            stance = self.event_stance if events else stance_load
            g, a = f.gyro, f.accel
            if len(g) == 3 and len(a) == 3:     # the frame's schema makes every field a number (else NaN: rejected)
                rows.append((f.t, *g, *a, f.knee_deg * RAD, f.ankle_deg * RAD, f.range_m, 1.0,
                             1.0 if f.lidar_valid else 0.0, 1.0 if stance else 0.0, 1.0 if f.saturated else 0.0))
            else:
                row = np.zeros(K.NI)
                frame_row(row, f.t, g, a, f.knee_deg * RAD, f.ankle_deg * RAD, f.range_m, bool(f.lidar_valid), stance,
                          bool(f.saturated))
                rows.append(tuple(row.tolist()))
            kept.append(f)
        m = len(kept)
        if not m:
            return []
        inp[:m] = rows
        steps0 = int(ekf.cnt[K.C_STEPS])
        t0 = time.perf_counter()
        out = ekf.step_frames(inp[:m], self._out[:m])
        us = (time.perf_counter() - t0) * 1e6
        self.batch_us.append(us)
        self.step_us.extend([us / m] * m)
        msgs = _leg_messages(out, kept)
        diverged = out[:, K.O_DIVERGED].tolist()
        return [(msg, bool(d), steps0 + i + 1) for i, (msg, d) in enumerate(zip(msgs, diverged))]

    def _step(self, s: _Set) -> EstimateLeg:
        """An assembled v1 sample set: what is missing is counted and stood in for."""
        if s.load is None:
            self.incomplete += 1
            fz = None
        else:
            f = s.load.force_n
            fz = float(f[2]) if len(f) == 3 else math.nan
        j = s.joints
        if j is None:
            self.missing_joints += 1
            j = self._last_joints
        else:
            self._last_joints = j
        if s.lidar is None:
            self.missing_lidar += 1
            rng, valid = None, False
        else:
            rng, valid = s.lidar.range_m, bool(s.lidar.valid)
        imu = s.imu
        if j is None:
            return self._step_values(s.t, imu.gyro, imu.accel, imu.saturated, math.nan, 0.0, math.nan, 0.0,
                                     rng, valid, fz)
        return self._step_values(s.t, imu.gyro, imu.accel, imu.saturated, j.knee_deg, j.knee_vel_dps,
                                 j.ankle_deg, j.ankle_vel_dps, rng, valid, fz)

    def _step_values(self, t, gyro, accel, saturated, knee_deg, knee_vel_dps, ankle_deg, ankle_vel_dps,
                     rng, valid, fz) -> EstimateLeg:
        """``fz`` None: no load sample (the phase stays)."""
        stance_load = self.detector.stance if fz is None else self.detector.update(fz)
        stance = self.event_stance if self.stance_source == "events" else stance_load
        t0 = time.perf_counter()
        e = self.ekf.step(t, gyro, accel, knee_deg * RAD, ankle_deg * RAD, rng, valid, stance, bool(saturated))
        self.step_us.append((time.perf_counter() - t0) * 1e6)
        return to_message(e, t, knee_vel_dps, ankle_vel_dps)

    # -- status
    def counters(self) -> dict[str, float]:
        c = {f"ekf.{k}": float(v) for k, v in self.ekf.counters.items()}
        if self.step_us:
            a = np.fromiter(self.step_us, float)
            c["step_us_p50"] = float(np.percentile(a, 50))
            c["step_us_p99"] = float(np.percentile(a, 99))
        if self.batch_us:
            a = np.fromiter(self.batch_us, float)
            c["batch_us_p50"] = float(np.percentile(a, 50))
            c["batch_us_p99"] = float(np.percentile(a, 99))
        c["diverged"] = float(self.ekf.diverged)
        c["stale_dropped"] = float(self.stale_dropped)
        c["incomplete_sets"] = float(self.incomplete)
        c["missing_lidar"] = float(self.missing_lidar)
        c["missing_joints"] = float(self.missing_joints)
        c["missing_imu"] = float(self.missing_imu)
        c["pending_sets"] = float(len(self.pending))
        c["pending_sets_max"] = float(self.max_pending_seen)
        c["hold_waits"] = float(self.hold_waits)
        return c
