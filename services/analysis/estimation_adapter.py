"""Bridge to the estimation engineer's offline EKF (``services.estimation.offline``).

Expected API (the estimation package owns it):

* ``reestimate(messages, cfg) -> list[EstimateLeg]`` — run the EKF over a recording's decoded
  messages ``(rig, topic, msg, log_time_ns)`` (sensors, gait events) with configuration ``cfg``;
* ``heel_toe_rmse_mm(estimates, truth, events) -> float`` — heel/toe RMSE in swing with truth
  re-expressed in the true step frame.

With LIDAR the recorded ``estimate/leg`` is scored when present (else a re-estimation with the
configuration in force); without LIDAR the same recording is estimated again with
``ekf.use_lidar = false``.

The per-recording work (:func:`session_estimation`, ~0.3 s of CPU per simulated second) can be done
ahead, e.g. by ``experiment``'s trial workers in parallel, and handed in with :func:`preload`:
:func:`run` then uses it for a recording whose file and ``ekf.*``/``leg.*``/``analysis.*`` settings
are unchanged, instead of computing it again.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from services.common import mcap_io

INPUT_TOPICS = ["sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load", "gait/events", "truth/leg",
                "estimate/leg"]
_PREFIXES = ("ekf.", "leg.", "analysis.")   # the settings a result depends on


def _messages(path: str) -> list:
    return list(mcap_io.read_messages(path, topics=INPUT_TOPICS))


def _table(estimates) -> Any:
    from services.analysis.session import EST_COLS, Table

    rows = [(e.t, *e.hip, *e.knee, *e.ankle, *e.heel, *e.toe, e.thigh_angle_deg, e.hip_height_m, float(e.lidar_used))
            for e in estimates]
    return Table(EST_COLS, np.asarray(rows, float).reshape(-1, len(EST_COLS)))


@dataclass
class SessionEstimate:
    """The estimation figures of one recording (picklable: it travels back from worker processes)."""
    n: int                        # truth samples (the pooling weight)
    with_lidar: float | None      # heel/toe RMSE, mm
    without_lidar: float | None
    table_with: Any = None        # re-estimate with LIDAR as a Table, when there was no recorded one
    table_no_lidar: Any = None
    note: str = ""


def _usable(r) -> float | None:
    return float(r) if r is not None and math.isfinite(r) else None


def session_estimation(offline, path: str, cfg: Mapping[str, Any], *, no_lidar: bool = True,
                       name: str | None = None) -> SessionEstimate:
    """One recording: its recorded estimate scored (re-estimated if absent) and, with ``no_lidar``,
    estimated again without the LIDAR.  Reads the file once."""
    msgs = _messages(path)
    truth = [mm for _, tp, mm, _ in msgs if tp == "truth/leg"]
    events = [mm for _, tp, mm, _ in msgs if tp == "gait/events"]
    sensors = [x for x in msgs if x[1] not in ("truth/leg", "estimate/leg")]
    est = [mm for _, tp, mm, _ in msgs if tp == "estimate/leg"]
    del msgs
    out = SessionEstimate(n=len(truth), with_lidar=None, without_lidar=None)
    if not est:
        est = offline.reestimate(sensors, cfg)
        out.note = f"{Path(path).stem if name is None else name}: no recorded estimate/leg, re-estimated"
        out.table_with = _table(est)
    out.with_lidar = _usable(offline.heel_toe_rmse_mm(est, truth, events))
    if no_lidar:
        c2 = cfg.copy() if hasattr(cfg, "copy") else dict(cfg)
        if hasattr(c2, "set"):
            c2.set("ekf.use_lidar", False)
        else:
            c2["ekf.use_lidar"] = False
        est2 = offline.reestimate(sensors, c2)
        out.table_no_lidar = _table(est2)
        out.without_lidar = _usable(offline.heel_toe_rmse_mm(est2, truth, events))
    return out


# ---------------------------------------------------------------- results computed ahead
_PRELOADED: dict[tuple, SessionEstimate] = {}


def _fingerprint(cfg: Mapping[str, Any]) -> str:
    items = cfg.as_dict().items() if hasattr(cfg, "as_dict") else cfg.items()
    keep = sorted((k, v) for k, v in items if k.startswith(_PREFIXES))
    return hashlib.sha1(json.dumps(keep, default=str).encode()).hexdigest()


def _key(path: str, cfg: Mapping[str, Any], no_lidar: bool) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (str(Path(path).resolve()), st.st_size, st.st_mtime_ns, _fingerprint(cfg), bool(no_lidar))


def preload(path: str, cfg: Mapping[str, Any], result: SessionEstimate, *, no_lidar: bool = True) -> None:
    """Hand in :func:`session_estimation` of ``path`` computed elsewhere with the same settings."""
    k = _key(str(path), cfg, no_lidar)
    if k is not None:
        _PRELOADED[k] = result


def clear_preloaded() -> None:
    _PRELOADED.clear()


def run(offline, sessions, cfg: Mapping[str, Any], keep: dict | None = None) -> dict[str, Any]:
    """``keep``, when given, receives ``keep["no_lidar"][session_index]`` = the no-LIDAR estimate as a Table
    (for Fig. 2)."""
    with_l: list[tuple[float, int]] = []
    without: list[tuple[float, int]] = []
    notes = []
    limit = int(cfg.get("analysis.reestimate_max_recordings", 0) or 0)
    no_lidar = bool(cfg.get("analysis.reestimate", True))
    used = 0
    for si, s in enumerate(sessions):
        if not s.path or not s.has_truth:
            continue
        if limit and used >= limit:
            notes.append(f"estimated on the first {limit} of the recordings (analysis.reestimate_max_recordings)")
            break
        used += 1
        k = _key(s.path, cfg, no_lidar)
        r = _PRELOADED.get(k) if k is not None else None
        if r is None:
            r = session_estimation(offline, s.path, cfg, no_lidar=no_lidar, name=s.name)
        if r.note:
            notes.append(r.note)
        if keep is not None:
            if r.table_with is not None:
                keep.setdefault("with_lidar", {})[si] = r.table_with
            if r.table_no_lidar is not None:
                keep.setdefault("no_lidar", {})[si] = r.table_no_lidar
        if r.with_lidar is not None:
            with_l.append((r.with_lidar, r.n))
        if r.without_lidar is not None:
            without.append((r.without_lidar, r.n))

    def pool(rs):  # RMSE pooled over sessions, weighted by sample count
        if not rs:
            return None
        w = np.array([n for _, n in rs], float)
        return float(np.sqrt(np.sum(w * np.array([r for r, _ in rs]) ** 2) / w.sum()))

    out = {"heel_toe_rmse_mm": pool(with_l), "heel_toe_rmse_mm_no_lidar": pool(without), "note": "; ".join(notes)}
    if out["heel_toe_rmse_mm"] and out["heel_toe_rmse_mm_no_lidar"]:
        out["lidar_improvement"] = 1.0 - out["heel_toe_rmse_mm"] / out["heel_toe_rmse_mm_no_lidar"]
    return out
