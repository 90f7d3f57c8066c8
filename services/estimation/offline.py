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
    """Run the EKF over sensor messages (in recorded order); one EstimateLeg per sample set."""
    r = EstimationRunner(cfg)
    out: list[EstimateLeg] = []
    for item in messages:
        m = _msg(item)
        if isinstance(m, Imu):
            e = r.on_imu(m)
        elif isinstance(m, Load):
            e = r.on_load(m)
        elif isinstance(m, Lidar):
            r.on_lidar(m)
            continue
        elif isinstance(m, Joints):
            r.on_joints(m)
            continue
        elif isinstance(m, GaitEvent):
            r.on_event(m)
            continue
        else:
            continue
        if e is not None:
            out.append(e)
    e = r.flush()
    if e is not None:
        out.append(e)
    return out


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
    for tr in truth:
        tr = _msg(tr)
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
