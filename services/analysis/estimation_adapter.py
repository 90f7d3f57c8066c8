"""Bridge to the estimation engineer's offline EKF (``services.estimation.offline``).

Expected API (the estimation package owns it):

* ``reestimate(messages, cfg) -> list[EstimateLeg]`` — run the EKF over a recording's decoded
  messages ``(rig, topic, msg, log_time_ns)`` (sensors, gait events) with configuration ``cfg``;
* ``heel_toe_rmse_mm(estimates, truth, events) -> float`` — heel/toe RMSE in swing with truth
  re-expressed in the true step frame.

With LIDAR the recorded ``estimate/leg`` is scored when present (else a re-estimation with the
configuration in force); without LIDAR the same recording is estimated again with
``ekf.use_lidar = false``.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from services.common import mcap_io

INPUT_TOPICS = ["sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load", "gait/events", "truth/leg",
                "estimate/leg"]


def _messages(path: str) -> list:
    return list(mcap_io.read_messages(path, topics=INPUT_TOPICS))


def _table(estimates) -> Any:
    from services.analysis.session import EST_COLS, Table

    rows = [(e.t, *e.hip, *e.knee, *e.ankle, *e.heel, *e.toe, e.thigh_angle_deg, e.hip_height_m, float(e.lidar_used))
            for e in estimates]
    return Table(EST_COLS, np.asarray(rows, float).reshape(-1, len(EST_COLS)))


def run(offline, sessions, cfg: Mapping[str, Any], keep: dict | None = None) -> dict[str, Any]:
    """``keep``, when given, receives ``keep["no_lidar"][session_index]`` = the no-LIDAR estimate as a Table
    (for Fig. 2)."""
    with_l: list[tuple[float, int]] = []
    without: list[tuple[float, int]] = []
    notes = []
    limit = int(cfg.get("analysis.reestimate_max_recordings", 0) or 0)
    used = 0
    for si, s in enumerate(sessions):
        if not s.path or not s.has_truth:
            continue
        if limit and used >= limit:
            notes.append(f"estimated on the first {limit} of the recordings (analysis.reestimate_max_recordings)")
            break
        used += 1
        msgs = _messages(s.path)
        truth = [mm for _, tp, mm, _ in msgs if tp == "truth/leg"]
        events = [mm for _, tp, mm, _ in msgs if tp == "gait/events"]
        sensors = [x for x in msgs if x[1] not in ("truth/leg", "estimate/leg")]
        est = [mm for _, tp, mm, _ in msgs if tp == "estimate/leg"]
        if not est:
            est = offline.reestimate(sensors, cfg)
            notes.append(f"{s.name}: no recorded estimate/leg, re-estimated")
            if keep is not None:
                keep.setdefault("with_lidar", {})[si] = _table(est)
        n = len(truth)
        r = offline.heel_toe_rmse_mm(est, truth, events)
        if r is not None and math.isfinite(r):
            with_l.append((float(r), n))
        if cfg.get("analysis.reestimate", True):
            c2 = cfg.copy() if hasattr(cfg, "copy") else dict(cfg)
            if hasattr(c2, "set"):
                c2.set("ekf.use_lidar", False)
            else:
                c2["ekf.use_lidar"] = False
            est2 = offline.reestimate(sensors, c2)
            if keep is not None:
                keep.setdefault("no_lidar", {})[si] = _table(est2)
            r2 = offline.heel_toe_rmse_mm(est2, truth, events)
            if r2 is not None and math.isfinite(r2):
                without.append((float(r2), n))

    def pool(rs):  # RMSE pooled over sessions, weighted by sample count
        if not rs:
            return None
        w = np.array([n for _, n in rs], float)
        return float(np.sqrt(np.sum(w * np.array([r for r, _ in rs]) ** 2) / w.sum()))

    out = {"heel_toe_rmse_mm": pool(with_l), "heel_toe_rmse_mm_no_lidar": pool(without), "note": "; ".join(notes)}
    if out["heel_toe_rmse_mm"] and out["heel_toe_rmse_mm_no_lidar"]:
        out["lidar_improvement"] = 1.0 - out["heel_toe_rmse_mm"] / out["heel_toe_rmse_mm_no_lidar"]
    return out
