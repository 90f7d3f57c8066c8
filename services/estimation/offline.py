"""Offline re-estimation of a recording and the paper's accuracy metric (section II-A, Fig. 2).

* :func:`reestimate` runs the EKF over a recording's sensor messages with a
  given configuration (e.g. ``ekf.use_lidar = false``), exactly as the service
  would (same :class:`~services.estimation.runner.EstimationRunner`).
* :func:`heel_toe_rmse_mm` is the RMSE of the heel and toe positions in swing
  against truth in the *true step frame*: for each swing, truth is re-expressed
  with the toe of the stance before it at the origin (x, y; the ground stays
  z = 0), the frame the estimator anchors at that stance (ARCHITECTURE.md).
  The true stance toe is taken at the last truth sample of that stance (toe-off:
  the toe is still at its stance position).  Swings without a preceding stance
  in the recording are skipped, as are samples with no estimate at the same t.
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np

from schemas.messages import EstimateLeg, GaitEvent, Imu, Joints, Lidar, Load, TruthLeg
from services.estimation.runner import EstimationRunner


def _msg(item):
    """Accept (rig, topic, msg, log_time_ns) tuples from mcap_io.read_messages, or bare messages."""
    return item[2] if isinstance(item, tuple) else item


def reestimate(messages: Iterable[Any], cfg: Mapping[str, object]) -> list[EstimateLeg]:
    """Run the EKF over sensor messages in rig-time order; one EstimateLeg per sample set.

    A live recording logs each batch at its arrival (wall clock), so its samples can come a
    little out of rig-time order; the sort (stable: a tick's messages keep their order) undoes it."""
    r = EstimationRunner(cfg)
    out: list[EstimateLeg] = []
    for m in sorted((_msg(item) for item in messages), key=_t):
        out.extend(r.on_message(m))
    out.extend(r.flush())
    return out


def _t(m) -> float:
    return m.t


def _key(t: float) -> int:
    return int(round(t * 1e6))


def swing_errors(estimates: Iterable[EstimateLeg], truth: Iterable[TruthLeg]) -> dict[str, np.ndarray]:
    """Per swing sample: estimate − truth (true step frame) for heel and toe, (N, 3) each, plus ``t``."""
    est = {}
    for e in estimates:
        e = _msg(e)
        est[_key(e.sensor_t or e.t)] = e
    out = {"t": [], "heel": [], "toe": [], "swing": []}
    anchor = None
    prev_stance = None
    for tr in sorted((_msg(x) for x in truth), key=_t):      # rig-time order (see reestimate)
        if tr.phase == "stance":
            prev_stance = tr
            continue
        if prev_stance is not None:
            anchor = np.array([prev_stance.toe[0], prev_stance.toe[1], 0.0])
            prev_stance = None
        if anchor is None:
            continue
        e = est.get(_key(tr.t))
        if e is None:
            continue
        out["t"].append(tr.t)
        out["swing"].append(tr.swing)
        out["heel"].append(np.asarray(e.heel) - (np.asarray(tr.heel) - anchor))
        out["toe"].append(np.asarray(e.toe) - (np.asarray(tr.toe) - anchor))
    return {k: np.asarray(v, float) for k, v in out.items()}


def heel_toe_rmse_mm(estimates: Iterable[EstimateLeg], truth: Iterable[TruthLeg],
                     events: Iterable[GaitEvent] | None = None) -> float | None:
    """RMSE of heel and toe positions in swing, mm, in the true step frame; None without any swing.

    ``events`` is accepted for the analysis API; the swing phases come from truth itself.
    """
    err = swing_errors(estimates, truth)
    if err["t"].size == 0:
        return None
    sq = np.concatenate((np.sum(err["heel"] ** 2, axis=1), np.sum(err["toe"] ** 2, axis=1)))
    v = float(np.sqrt(np.mean(sq)) * 1000.0)
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------- array form, for tune-ekf

INPUT_TOPICS = ["sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load", "gait/events", "truth/leg"]


def extract_samples(messages: Iterable[Any]) -> dict[str, Any]:
    """One row per IMU sample: the sensor set of that t (NaN where a sample is missing), the phase from
    gait/events, and truth in the true step frame (heel, toe; ``swing`` mask).  Re-running the EKF on
    these arrays (:func:`run_samples`) is what :func:`reestimate` does, without the message handling."""
    rows: dict[int, dict] = {}
    order: list[int] = []
    events: list[tuple[float, str]] = []
    truth: list[TruthLeg] = []
    for item in messages:
        m = _msg(item)
        if isinstance(m, GaitEvent):
            events.append((m.t, m.kind))
            continue
        if isinstance(m, TruthLeg):
            truth.append(m)
            continue
        if not isinstance(m, (Imu, Lidar, Joints, Load)):
            continue
        k = _key(m.t)
        if isinstance(m, Imu):
            if k not in rows:
                order.append(k)
            rows[k] = {"t": m.t, "imu": m}
        elif k in rows:
            rows[k][type(m).__name__] = m
    n = len(order)
    s: dict[str, Any] = {"t": np.empty(n), "gyro": np.empty((n, 3)), "accel": np.empty((n, 3)),
                         "sat": np.zeros(n, bool), "lidar": np.full(n, np.nan), "lidar_present": np.zeros(n, bool),
                         "lidar_valid": np.zeros(n, bool), "knee": np.full(n, np.nan), "ankle": np.full(n, np.nan),
                         "fz": np.full(n, np.nan), "stance_events": np.zeros(n, bool)}
    for i, k in enumerate(order):
        r = rows[k]
        imu = r["imu"]
        s["t"][i] = r["t"]
        s["gyro"][i] = imu.gyro if len(imu.gyro) == 3 else np.nan
        s["accel"][i] = imu.accel if len(imu.accel) == 3 else np.nan
        s["sat"][i] = imu.saturated
        if "Lidar" in r:
            s["lidar_present"][i] = True
            s["lidar"][i] = r["Lidar"].range_m
            s["lidar_valid"][i] = r["Lidar"].valid
        if "Joints" in r:
            s["knee"][i] = r["Joints"].knee_deg * math.pi / 180.0
            s["ankle"][i] = r["Joints"].ankle_deg * math.pi / 180.0
        if "Load" in r and len(r["Load"].force_n) == 3:
            s["fz"][i] = r["Load"].force_n[2]
    st, j = False, 0
    events.sort()
    for i in range(n):
        while j < len(events) and events[j][0] <= s["t"][i] + 1e-9:
            kind = events[j][1]
            st = True if kind in ("heel_strike", "toe_strike") else (False if kind == "toe_off" else st)
            j += 1
        s["stance_events"][i] = st
    # truth in the true step frame, aligned to the samples
    s["has_truth"] = bool(truth)
    s["swing"] = np.zeros(n, bool)
    s["truth_heel"] = np.full((n, 3), np.nan)
    s["truth_toe"] = np.full((n, 3), np.nan)
    index = {k: i for i, k in enumerate(order)}
    anchor, prev = None, None
    for tr in truth:
        if tr.phase == "stance":
            prev = tr
            continue
        if prev is not None:
            anchor = np.array([prev.toe[0], prev.toe[1], 0.0])
            prev = None
        i = index.get(_key(tr.t))
        if anchor is None or i is None:
            continue
        s["swing"][i] = True
        s["truth_heel"][i] = np.asarray(tr.heel) - anchor
        s["truth_toe"][i] = np.asarray(tr.toe) - anchor
    return s


def run_samples(s: Mapping[str, Any], cfg: Mapping[str, object]) -> dict[str, np.ndarray]:
    """The EKF over :func:`extract_samples` arrays with ``cfg``: heel and toe (N, 3) in its step frame."""
    from services.common.leg_model import LegModel
    from services.estimation.ekf import EKFParams, LegEKF, StanceDetector, ekf_leg_params

    ekf = LegEKF(LegModel(ekf_leg_params(cfg)), EKFParams.from_config(cfg))
    det = StanceDetector(float(cfg["ekf.load_on_n"]), float(cfg["ekf.load_off_n"]))
    events = str(cfg["ekf.stance_source"]) == "events"
    n = s["t"].size
    heel, toe = np.empty((n, 3)), np.empty((n, 3))
    t, gyro, accel, sat = s["t"].tolist(), s["gyro"].tolist(), s["accel"].tolist(), s["sat"].tolist()
    lid, lp, lv = s["lidar"].tolist(), s["lidar_present"].tolist(), s["lidar_valid"].tolist()
    kn, an, fz, se = s["knee"].tolist(), s["ankle"].tolist(), s["fz"].tolist(), s["stance_events"].tolist()
    for i in range(n):
        st_load = det.update(fz[i])
        e = ekf.step(t[i], gyro[i], accel[i], kn[i], an[i], lid[i] if lp[i] else None, lv[i],
                     se[i] if events else st_load, sat[i])
        heel[i] = e.points["heel"]
        toe[i] = e.points["toe"]
    return {"heel": heel, "toe": toe}


def rmse_samples(est: Mapping[str, np.ndarray], s: Mapping[str, Any]) -> tuple[float, int]:
    """Heel/toe RMSE in swing, mm, of :func:`run_samples` output; and the number of swing samples."""
    m = s["swing"]
    if not m.any():
        return math.nan, 0
    sq = np.concatenate((np.sum((est["heel"][m] - s["truth_heel"][m]) ** 2, axis=1),
                         np.sum((est["toe"][m] - s["truth_toe"][m]) ** 2, axis=1)))
    return float(np.sqrt(np.mean(sq)) * 1000.0), int(m.sum())
