"""Where trips are lost: the trip ladder (issue 22, item 4).

For every elicited swing of a trial, the reactive planner (:class:`services.planning.planner.SwingPlanner`,
the object the planning service runs) is replayed open loop on the recorded inputs, on the planner's 10 ms
grid, its plan followed perfectly, with one layer after another replaced by the truth:

1. ``ekf_gp`` -- what ran: the EKF pose (``estimate/leg``) and the recorded GP forecast (``predict/hip``);
2. ``truth_pose_gp`` -- the true pose, and the GP forecast conditioned on the true poses (the model of the
   trial, :class:`services.prediction.scheduler.ForecastScheduler` as the prediction service runs it);
3. ``oracle`` -- the true pose and the true future thigh angle and hip height (no uncertainty);
4. ``avoidable`` -- whether any knee and ankle trajectory within the joint ranges and velocity limits
   (``planner.limits.*``) keeps the toe and heel above the ground: at each instant the best reachable
   knee/ankle pair from the toe-off state (an upper bound: a swing that fails it cannot be saved).

Over the reactive swings the ladder starts one step higher, at what ran (the truth detector) and the plans
that ran followed perfectly (``recorded_plan``): the step between them is the drive's (the leg not following
the plan).  Each replay is judged as the analysis' counterfactual is (:func:`services.analysis.metrics.replay_contact`:
the swing's true thigh angle and hip height, ``analysis.cf_*``), so the rungs are comparable with each other
and with ``counterfactual_trip_rate``.  The rung where the trip rate falls most is the layer that loses the
most trips.  Summary keys (:func:`ladder`): ``avoidable_trip_rate`` (the share of elicited swings on which
the minimum-jerk reference trips and that some trajectory could have saved) and
``reactive_avoided_of_avoidable`` (of the reactive swings among those, the share the reactive controller
did not trip on, by the truth detector).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from schemas.messages import PredictHip
from services.analysis.metrics import (desired_joint_angles, find_swings, minjerk_reference_angles, planned_duration,
                                       replay_contact)
from services.analysis.session import Session
from services.common.leg_model import LegModel, LegParams

RAD = math.pi / 180.0
RUNGS = ("ekf_gp", "truth_pose_gp", "oracle")


def _truth_window(s: Session, w, d: float, cfg):
    tw = s.truth.window(w.t0 + cfg["analysis.cf_start_frac"] * d, w.t1, inclusive=True)
    if len(tw) < 2:
        return None
    dt = float(np.median(np.diff(tw["t"])))
    step = max(1, int(round(cfg["analysis.cf_step_s"] / dt))) if dt > 0 else 1
    data = tw.data[::step]
    return data[:, tw.idx["t"]], np.radians(data[:, tw.idx["thigh_deg"]]), data[:, tw.idx["hip_h"]]


def _plans_at(plans: list[tuple[float, Any, Any]], t: np.ndarray, t0: float) -> tuple[np.ndarray, np.ndarray]:
    """The newest replayed plan at each instant (issued at rig time ``tp``), evaluated at swing time."""
    tp = np.array([p[0] for p in plans])
    which = np.clip(np.searchsorted(tp, t, side="right") - 1, 0, len(plans) - 1)
    k, a = np.empty(len(t)), np.empty(len(t))
    for j in np.unique(which):
        sel = which == j
        k[sel] = plans[j][1].eval(t[sel] - t0)
        a[sel] = plans[j][2].eval(t[sel] - t0)
    return k, a


def _truth_at(s: Session, t: float, col: str) -> float:
    i = s.truth.at(t)
    return float(s.truth[col][i]) if i is not None else math.nan


def _pose(table, t: float) -> tuple[float, float, float] | None:
    """(thigh rad, hip m, hip rate m/s over 20 ms) of ``table`` at or before ``t``."""
    i = table.at(t)
    if i is None:
        return None
    tt = table["t"]
    j = int(np.searchsorted(tt, tt[i] - 0.02))
    rate = (table["hip_h"][i] - table["hip_h"][j]) / (tt[i] - tt[j]) if tt[i] > tt[j] else None
    return float(table["thigh_deg"][i]) * RAD, float(table["hip_h"][i]), rate


class _GPOnTruth:
    """The prediction service's scheduler, fed the true poses of a session (rung 2)."""

    def __init__(self, model_path: str, cfg):
        from services.planning.minjerk import MinJerkPlanner
        from services.prediction import model_file
        from services.prediction.scheduler import ForecastScheduler, SchedulerParams

        pred = model_file.load(model_path)
        pred = pred.with_white_floor(cfg["gp.min_white_std_deg"] * RAD, cfg["gp.min_white_std_mm"] / 1e3)   # as the node does
        self.sched = ForecastScheduler(pred, SchedulerParams.from_config(cfg), MinJerkPlanner.from_config(cfg).swing_duration)

    def swing(self, s: Session, w, t_prev_land: float | None) -> dict[float, PredictHip]:
        sc = self.sched
        if t_prev_land is not None:
            sc.event("heel_strike", t_prev_land, w.index - 1)
        sc.event("toe_off", w.t0, w.index)
        tw = s.truth.window(w.t0, w.t1)
        out = {}
        for t, th, h in zip(tw["t"], tw["thigh_deg"], tw["hip_h"]):
            o = sc.pose(float(t), float(th) * RAD, float(h), float(t), "swing")
            if o is not None:
                out[round(float(t), 4)] = o.to_message()
        sc.event("heel_strike", w.t1, w.index)
        return out


def _oracle_forecast(s: Session, w, tc: float, st: float, d: float) -> PredictHip:
    ft = np.linspace(st, max(d, st + 0.05) + 0.05, 30)
    tw = s.truth
    th = np.interp(w.t0 + ft, tw["t"], tw["thigh_deg"])
    hh = np.interp(w.t0 + ft, tw["t"], tw["hip_h"])
    z = [0.0] * len(ft)
    return PredictHip(t=tc, swing_time=st, horizon_s=ft.tolist(), thigh_angle_deg=th.tolist(), thigh_angle_std=z,
                      hip_height_m=hh.tolist(), hip_height_std=z, swing=w.index)


def replay_swing(s: Session, w, cfg, rung: str, gp: _GPOnTruth | None = None, t_prev_land: float | None = None,
                 model: LegModel | None = None) -> bool | None:
    """Counterfactual trip of the reactive planner replayed on this swing with ``rung``'s inputs (None: no data)."""
    from services.planning.planner import SwingPlanner
    from services.planning.session import PlanningSession

    d = planned_duration(s, w)
    win = _truth_window(s, w, d, cfg)
    if win is None or not math.isfinite(d):
        return None
    t, th, hh = win
    sp = SwingPlanner.from_config(cfg)
    helper = PlanningSession.__new__(PlanningSession)      # only its forecast splice (forecast_arrays)
    k0, a0 = _truth_at(s, w.t0, "knee_deg") * RAD, _truth_at(s, w.t0, "ankle_deg") * RAD
    k1, a1 = _truth_at(s, w.t0 + 0.01, "knee_deg") * RAD, _truth_at(s, w.t0 + 0.01, "ankle_deg") * RAD
    ref = sp.start_swing(d, (k0, (k1 - k0) / 0.01, 0.0), (a0, (a1 - a0) / 0.01, 0.0))
    plans = [(w.t0, ref.knee, ref.ankle)]
    recorded = sorted((p for p in s.predicts if p.swing == w.index and w.t0 - 1e-6 <= p.t <= w.t1), key=lambda p: p.t)
    fts = np.array([p.t for p in recorded])
    gp_out = gp.swing(s, w, t_prev_land) if rung == "truth_pose_gp" and gp is not None else {}
    period = 1.0 / cfg["planner.rate_hz"]
    tc = math.floor(w.t0 / period + 1e-6) * period + period
    min_h = cfg["planner.min_horizon_s"]
    while tc < w.t1 - 1e-9:
        st = tc - w.t0
        if d - st < min_h:
            break
        pose = _pose(s.estimate if rung == "ekf_gp" else s.truth, tc)
        if pose is None:
            tc += period
            continue
        if rung == "ekf_gp":
            j = int(np.searchsorted(fts, tc + 1e-6)) - 1
            fc = recorded[j] if j >= 0 and tc - recorded[j].t <= cfg["planner.forecast_max_age_s"] else None
        elif rung == "truth_pose_gp":
            fc = gp_out.get(round(tc, 4))
            if fc is None:
                cands = [v for k, v in gp_out.items() if k <= tc + 1e-6]
                fc = cands[-1] if cands and tc - cands[-1].t <= cfg["planner.forecast_max_age_s"] else None
        else:
            fc = _oracle_forecast(s, w, tc, st, d)
        if fc is not None and fc.horizon_s:
            helper.pose_thigh, helper.pose_hip = pose[0], pose[1]
            try:
                ft, fth, sth, zh, szh, prior = helper.forecast_arrays(fc, st)
                knee, ankle = plans[-1][1], plans[-1][2]
                ks = (float(knee.eval(st)), float(knee.eval(st, 1)))
                as_ = (float(ankle.eval(st)), float(ankle.eval(st, 1)))
                res = sp.plan(st, d, ks, as_, ft, fth, sth, zh, szh, with_bounds=False,
                              height_prior=prior if rung != "oracle" else None, height_rate=pose[2])
                plans.append((tc, res.knee, res.ankle))
            except ValueError:
                pass        # the service falls back to minimum jerk: the plan in force stays
        tc += period
    k, a = _plans_at(plans, t, w.t0)
    model = model or LegModel(LegParams.from_config(cfg))
    return replay_contact(model, t, th, hh, k, a, w.t0 + cfg["analysis.cf_end_frac"] * d, cfg["analysis.cf_tolerance_m"])[0]


def avoidable(s: Session, w, cfg, model: LegModel, n_knee: int = 36, n_ankle: int = 12) -> bool | None:
    """Can any knee/ankle trajectory within the limits keep the toe and heel above the ground until the landing
    phase?  At each instant, the best pair reachable from the toe-off state at the velocity limits (an upper
    bound of what one trajectory can do)."""
    d = planned_duration(s, w)
    win = _truth_window(s, w, d, cfg)
    if win is None:
        return None
    t, th, hh = win
    t_land = w.t0 + cfg["analysis.cf_end_frac"] * d
    sel = t <= t_land
    if not sel.any():
        return False
    t, th, hh = t[sel], th[sel], hh[sel]
    k0, a0 = _truth_at(s, w.t0, "knee_deg"), _truth_at(s, w.t0, "ankle_deg")
    kmin, kmax, kv = cfg["planner.limits.knee_min_deg"], cfg["planner.limits.knee_max_deg"], cfg["planner.limits.knee_vel_dps"]
    amin, amax, av = cfg["planner.limits.ankle_min_deg"], cfg["planner.limits.ankle_max_deg"], cfg["planner.limits.ankle_vel_dps"]
    dt = t - w.t0
    u = np.linspace(0.0, 1.0, n_knee)[None, :]
    v = np.linspace(0.0, 1.0, n_ankle)[None, :]
    klo, khi = np.maximum(kmin, k0 - kv * dt), np.minimum(kmax, k0 + kv * dt)
    alo, ahi = np.maximum(amin, a0 - av * dt), np.minimum(amax, a0 + av * dt)
    K = (klo[:, None] + (khi - klo)[:, None] * u)[:, :, None] * np.ones((1, 1, n_ankle))
    A = (alo[:, None] + (ahi - alo)[:, None] * v)[:, None, :] * np.ones((1, n_knee, 1))
    pts = model.planar(th[:, None, None] + 0 * K, hh[:, None, None] + 0 * K, np.radians(K), np.radians(A))
    low = np.minimum(pts["toe"][..., 2], pts["heel"][..., 2]).reshape(len(t), -1).max(axis=1)
    return bool(np.all(low >= -cfg["analysis.cf_tolerance_m"]))


def ladder(sessions: list[Session], cfg: Mapping[str, Any], model_path: str | None, max_swings: int = 0,
           say=None) -> dict[str, Any]:
    """The ladder over the elicited swings of ``sessions`` (at most ``max_swings``, 0 = all)."""
    model = LegModel(LegParams.from_config(cfg))
    gp = _GPOnTruth(model_path, cfg) if model_path else None
    rows = []
    for si, s in enumerate(sessions):
        if not s.has_truth:
            continue
        trips = {tr.swing for tr in s.trips}
        prev_land = None
        for w in find_swings(s, si):
            if max_swings and len(rows) >= max_swings:
                break
            row = {"session": si, "swing": w.index, "controller": w.controller, "trip": w.index in trips}
            d = planned_duration(s, w)
            win = _truth_window(s, w, d, cfg)
            if win is not None:       # would the minimum-jerk reference have tripped? (the planner's, plan/bounds)
                tt, th, hh = win
                bounds = [b for b in s.bounds if b.swing == w.index and w.t0 - 0.05 <= b.t <= w.t1]
                refa = minjerk_reference_angles(bounds, tt, w.t0) if bounds else None
                if refa is None:
                    from services.planning.minjerk import MinJerkPlanner

                    k0, a0 = _truth_at(s, w.t0, "knee_deg") * RAD, _truth_at(s, w.t0, "ankle_deg") * RAD
                    p = MinJerkPlanner.from_config(cfg).plan(d, k0, 0.0, a0, 0.0)
                    refa = (p.knee.eval(tt - w.t0), p.ankle.eval(tt - w.t0))
                row["minjerk_cf"] = replay_contact(model, tt, th, hh, *refa, w.t0 + cfg["analysis.cf_end_frac"] * d,
                                                   cfg["analysis.cf_tolerance_m"])[0]
                own = [p for p in s.plans if p.swing == w.index and p.controller == w.controller and w.t0 - 0.05 <= p.t <= w.t1]
                if own:    # the plans that ran, followed perfectly: what the drive's tracking cost is measured against
                    row["recorded_plan"] = replay_contact(model, tt, th, hh, *desired_joint_angles(own, tt, w.t0),
                                                          w.t0 + cfg["analysis.cf_end_frac"] * d,
                                                          cfg["analysis.cf_tolerance_m"])[0]
            for r in RUNGS:
                if r == "truth_pose_gp" and gp is None:
                    continue
                row[r] = replay_swing(s, w, cfg, r, gp, prev_land, model)
            row["avoidable"] = avoidable(s, w, cfg, model)
            rows.append(row)
            prev_land = w.t1
        if max_swings and len(rows) >= max_swings:
            break
    return summarize(rows) | {"rows": rows}


def _rate(rows, key) -> float | None:
    v = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(v)) if v else None


def summarize(rows: list[dict]) -> dict[str, Any]:
    """Trip rates per rung (all elicited swings), the avoidable share, and what the reactive controller saved."""
    n = len(rows)
    doc: dict[str, Any] = {"swings": n}
    if not n:
        return doc
    doc["rungs"] = {"minjerk_reference": _rate(rows, "minjerk_cf"),
                    "ran_reactive": _rate([r for r in rows if r["controller"] == "reactive"], "trip"),
                    **{r: _rate(rows, r) for r in RUNGS},
                    "best_possible": (1.0 - _rate(rows, "avoidable")) if _rate(rows, "avoidable") is not None else None}
    # the same rungs over the reactive swings alone, from what ran (the truth detector) down: the first step is
    # the drive (the leg did not follow the plan), the next ones the replays
    rs = [r for r in rows if r["controller"] == "reactive"]
    if rs:
        doc["reactive_rungs"] = {"ran": _rate(rs, "trip"), "recorded_plan": _rate(rs, "recorded_plan"),
                                 **{r: _rate(rs, r) for r in RUNGS},
                                 "best_possible": (1.0 - _rate(rs, "avoidable")) if _rate(rs, "avoidable") is not None else None}
        seq = [(k, v) for k, v in doc["reactive_rungs"].items() if v is not None]
        st = [(a[0] + " → " + b[0], a[1] - b[1]) for a, b in zip(seq, seq[1:])]
        if st:
            top = max(st, key=lambda x: x[1])
            doc["reactive_largest_loss"] = {"between": top[0], "trip_rate": top[1]}
    av = [r for r in rows if r.get("minjerk_cf") and r.get("avoidable")]
    doc["avoidable_trip_rate"] = len(av) / n
    doc["unavoidable_trip_rate"] = sum(1 for r in rows if r.get("minjerk_cf") and r.get("avoidable") is False) / n
    re = [r for r in av if r["controller"] == "reactive"]
    doc["reactive_avoidable_swings"] = len(re)
    doc["reactive_avoided_of_avoidable"] = (sum(1 for r in re if not r["trip"]) / len(re)) if re else None
    # where the trips are lost: the largest fall between consecutive rungs
    order = ["ekf_gp", "truth_pose_gp", "oracle", "best_possible"]
    vals = [(k, doc["rungs"].get(k)) for k in order if doc["rungs"].get(k) is not None]
    steps = [(a[0] + " → " + b[0], a[1] - b[1]) for a, b in zip(vals, vals[1:])]
    if steps:
        worst = max(steps, key=lambda x: x[1])
        doc["largest_loss"] = {"between": worst[0], "trip_rate": worst[1]}
    return doc


def figure(doc: dict[str, Any], out_dir=None, dpi: int = 100):
    """The ladder figure: trip rate per rung over the same elicited swings (a :class:`plots.Drawn`)."""
    import io

    from services.analysis.plots import Drawn

    rungs = doc.get("rungs") or {}
    labels = [("minjerk_reference", "min-jerk\nreference"), ("ran_reactive", "reactive\n(ran)"),
              ("ekf_gp", "replay:\nEKF + GP"), ("truth_pose_gp", "truth pose\n+ GP"),
              ("oracle", "truth pose\n+ true hip"), ("best_possible", "any trajectory\nwithin limits")]
    have = [(lab, rungs[k]) for k, lab in labels if rungs.get(k) is not None]
    if not have:
        return Drawn("fig9_trip_ladder", None, "no elicited swings with truth")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 3.4))
    xs = np.arange(len(have))
    ax.bar(xs, [100 * v for _, v in have], color=["#999", "#c44", "#48c", "#48c", "#48c", "#4a4"][:len(have)])
    ax.set_xticks(xs, [lab for lab, _ in have], fontsize=8)
    ax.set_ylabel("trip rate, % of elicited swings")
    ax.set_title(f"Trip ladder over {doc.get('swings', 0)} elicited swings (counterfactual, plan followed perfectly)",
                 fontsize=9)
    for x, (_, v) in zip(xs, have):
        ax.text(x, 100 * v + 1, f"{100 * v:.0f}%", ha="center", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    png = buf.getvalue()
    if out_dir is not None:
        from pathlib import Path

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "fig9_trip_ladder.png").write_bytes(png)
    note = (f"largest loss {doc['largest_loss']['between']} ({100 * doc['largest_loss']['trip_rate']:.0f} points)"
            if doc.get("largest_loss") else "")
    return Drawn("fig9_trip_ladder", png, note)
