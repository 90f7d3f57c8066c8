"""Outcome metrics of sessions (ARCHITECTURE.md "Outcome metrics"; paper II-D and III).

Pure functions over :class:`~services.analysis.session.Session` columns; no I/O except the optional
call into the estimation engineer's offline EKF for the no-LIDAR RMSE.

Definitions
-----------
* **Swing** ``i``: from its ``toe_off`` gait event to the first ``heel_strike`` / ``toe_strike`` of the
  same swing index (without gait events: the truth ``phase`` runs).  Its controller is the event's.
* **Trip** (with truth): the swing has at least one ``truth/trips`` message (scuff or toe strike);
  a swing counts once.  **Without truth** (a real session) the swing is a trip when
  ∫|GRF| dt > ``analysis.scuff_grf_integral_ns`` (scuff), or landing knee > ``analysis.toe_strike_knee_deg``
  (toe strike), or its ending gait event is ``toe_strike``.
* ``trip_rate`` = trips / swings; ``trip_reduction`` = 1 − rate(reactive) / rate(minjerk).
* ``landing_knee_deg``: knee angle at the strike that ends the swing (truth, else the encoders).
* ``swing_grf_integral_ns``: ∫|GRF| dt from toe-off to the strike (load cell, else truth).
* ``toe_vs_hip_height_slope``: least-squares slope of mean toe height against mean hip height per swing.
* ``counterfactual_trip_rate``: the swing's true thigh angle and hip height (truth/leg) with the
  controller's desired joint trajectory followed perfectly — at each instant the newest plan on
  ``plan/trajectory`` of that swing, evaluated at swing time since toe-off — through ``LegModel.planar``;
  a counterfactual trip is toe or heel below −``analysis.cf_tolerance_m`` between ``cf_start_frac`` and
  ``cf_end_frac`` of the planned swing duration (a scuff or premature landing), or a landing toe first
  (first contact in the landing phase, up to the true landing, with the toe lower than the heel).  For reactive swings the
  planner's minimum-jerk reference (``plan/bounds``) gives ``counterfactual_minjerk_trip_rate``: the
  paper's "would the user have tripped with minimum jerk on these steps".
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from services.analysis.session import CONTROLLERS, Session
from services.common.leg_model import LegModel, LegParams

_END = ("heel_strike", "toe_strike")
_SOLVED = ("ok", "soft", "reused")
_CTRL_NAME = {0: "minjerk", 1: "reactive", -1: "none"}


# ---------------------------------------------------------------- swings
@dataclass
class Swing:
    session: int
    index: int
    controller: str
    t0: float
    t1: float
    end_kind: str
    landing_knee_deg: float = math.nan
    grf_integral_ns: float = math.nan
    mean_toe_m: float = math.nan
    mean_hip_m: float = math.nan
    trip: bool = False
    trip_kinds: list[str] = field(default_factory=list)
    cf_contact: bool | None = None          # own desired trajectory, followed perfectly
    cf_clearance_m: float = math.nan        # lowest toe/heel height in the checked window
    cf_minjerk_contact: bool | None = None  # the min-jerk reference instead (reactive swings)

    @property
    def duration(self) -> float:
        return self.t1 - self.t0


def find_swings(s: Session, session_index: int = 0) -> list[Swing]:
    """Complete swings (toe-off and landing both recorded), in time order."""
    out: list[Swing] = []
    if s.events:
        open_: dict[int, Any] = {}
        for e in s.events:
            if e.kind == "toe_off":
                open_[e.swing] = e
            elif e.kind in _END and e.swing in open_:
                st = open_.pop(e.swing)
                ctrl = st.controller if st.controller != "none" else e.controller
                out.append(Swing(session_index, e.swing, ctrl, st.t, e.t, e.kind))
        return sorted(out, key=lambda w: w.t0)
    if s.has_truth:  # no gait events: runs of phase == swing in the truth
        ph = s.truth["phase"]
        t = s.truth["t"]
        d = np.diff(np.concatenate([[0], (ph == 1).astype(int), [0]]))
        starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        for a, b in zip(starts, ends):
            if a == 0 or b >= len(t):
                continue  # cut by the recording's start or end
            out.append(Swing(session_index, int(s.truth["swing"][a]), _CTRL_NAME.get(int(s.truth["controller"][a]), "none"),
                             float(t[a]), float(t[b]), "heel_strike"))
    return out


# ---------------------------------------------------------------- per-swing quantities
def landing_knee_deg(s: Session, t_strike: float) -> float:
    """Knee angle at the strike: truth if recorded, else the encoders."""
    for tb in (s.truth, s.joints):
        i = tb.at(t_strike)
        if i is not None and abs(tb["t"][i] - t_strike) < 0.05:
            return float(tb["knee_deg"][i])
    return math.nan


def grf_integral_ns(s: Session, t0: float, t1: float, source: str = "auto", end_margin_s: float = 0.0) -> float:
    """∫|F| dt over [t0, t1 − margin) by the trapezoid rule, N·s."""
    t1 = t1 - end_margin_s
    if source in ("auto", "load") and len(s.load):
        w = s.load.window(t0, t1)
        f = np.linalg.norm(w.data[:, 1:4], axis=1)
    elif source in ("auto", "truth") and s.has_truth:
        w = s.truth.window(t0, t1)
        f = np.linalg.norm(w.xyz("grf"), axis=1)
    else:
        return math.nan
    if len(w) < 2:
        return 0.0 if len(w) else math.nan
    return float(np.trapezoid(f, w["t"]) if hasattr(np, "trapezoid") else np.trapz(f, w["t"]))


def toe_hip_means(s: Session, t0: float, t1: float) -> tuple[float, float]:
    """Mean toe height and mean hip height over the swing (truth, else the estimate)."""
    for tb in (s.truth, s.estimate):
        if len(tb):
            w = tb.window(t0, t1)
            if len(w):
                return float(np.mean(w["toe_z"])), float(np.mean(w["hip_h"]))
    return math.nan, math.nan


def desired_joint_angles(plans: list, t: np.ndarray, t_toe_off: float) -> tuple[np.ndarray, np.ndarray]:
    """Knee and ankle (rad) commanded at rig times ``t`` by a sequence of plans (sorted by ``plan.t``):
    at each instant the newest plan issued at or before it (the first before any), evaluated at swing
    time (knots are swing time since toe-off).  Toe-off is ``plan.t − plan.swing_time`` when the plan
    states its swing time, else ``t_toe_off`` (the gait event)."""
    from services.planning.spline import PiecewiseQuintic

    pt = np.array([p.t for p in plans])
    which = np.clip(np.searchsorted(pt, t, side="right") - 1, 0, len(plans) - 1)
    knee = np.empty(len(t))
    ankle = np.empty(len(t))
    for j in np.unique(which):
        p = plans[j]
        sel = which == j
        t0 = p.t - p.swing_time if p.swing_time > 0 else t_toe_off
        s = t[sel] - t0
        knee[sel] = PiecewiseQuintic.from_msg(p.knee).eval(s)
        ankle[sel] = PiecewiseQuintic.from_msg(p.ankle).eval(s)
    return knee, ankle


def minjerk_reference_angles(bounds: list, t: np.ndarray, t0: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The planner's minimum-jerk reference (``plan/bounds``) at rig times ``t`` (rad), or None."""
    bounds = [b for b in bounds if b.minjerk_knee_deg and b.minjerk_ankle_deg and len(b.sample_s) == len(b.minjerk_knee_deg)]
    if not bounds:
        return None
    bt = np.array([b.t for b in bounds])
    which = np.clip(np.searchsorted(bt, t, side="right") - 1, 0, len(bounds) - 1)
    knee = np.empty(len(t))
    ankle = np.empty(len(t))
    for j in np.unique(which):
        b = bounds[j]
        sel = which == j
        s = t[sel] - t0
        knee[sel] = np.radians(np.interp(s, b.sample_s, b.minjerk_knee_deg))
        ankle[sel] = np.radians(np.interp(s, b.sample_s, b.minjerk_ankle_deg))
    return knee, ankle


def lowest_point(model: LegModel, thigh_rad, hip_h, knee_rad, ankle_rad) -> np.ndarray:
    """min(toe z, heel z) through the planar kinematics, per sample."""
    pts = model.planar(thigh_rad, hip_h, knee_rad, ankle_rad)
    return np.minimum(pts["toe"][..., 2], pts["heel"][..., 2])


def planned_duration(s: Session, w: Swing) -> float:
    """The swing's planned duration (first plan of the swing), else its true duration."""
    for p in s.plans:
        if p.swing == w.index and w.t0 - 0.05 <= p.t <= w.t1 and p.swing_duration_s > 0:
            return float(p.swing_duration_s)
    return w.duration


def replay_contact(model: LegModel, t: np.ndarray, thigh_rad: np.ndarray, hip_h: np.ndarray, knee_rad: np.ndarray,
                   ankle_rad: np.ndarray, t_landing: float, tol: float) -> tuple[bool, float]:
    """Counterfactual trip of one swing: a ground contact (toe or heel below −tol) before ``t_landing``
    (a scuff or premature landing), or a landing toe first (the first contact after ``t_landing``
    has the toe lower than the heel).  Returns (trip, lowest toe/heel height before the landing)."""
    pts = model.planar(thigh_rad, hip_h, knee_rad, ankle_rad)
    toe, heel = pts["toe"][..., 2], pts["heel"][..., 2]
    low = np.minimum(toe, heel)
    before = t <= t_landing
    clearance = float(np.min(low[before])) if before.any() else math.nan
    if before.any() and clearance < -tol:
        return True, clearance
    land = ~before & (low < -tol)
    if land.any():
        j = int(np.argmax(land))
        return bool(toe[j] < heel[j]), clearance
    return False, clearance


def counterfactual(s: Session, w: Swing, model: LegModel, cfg: Mapping[str, Any]) -> None:
    """Fill ``w.cf_contact``, ``w.cf_clearance_m`` and ``w.cf_minjerk_contact`` (None where unknown).

    The replay runs from ``cf_start_frac`` of the planned swing duration to the true landing; the
    landing phase starts at ``cf_end_frac`` of the planned duration."""
    if not s.has_truth:
        return
    d = planned_duration(s, w)
    tw = s.truth.window(w.t0 + cfg["analysis.cf_start_frac"] * d, w.t1, inclusive=True)
    if len(tw) < 2:
        return
    dt = float(np.median(np.diff(tw["t"])))
    stride = max(1, int(round(cfg["analysis.cf_step_s"] / dt))) if dt > 0 else 1
    data = tw.data[::stride]
    t = data[:, tw.idx["t"]]
    th = np.radians(data[:, tw.idx["thigh_deg"]])
    hh = data[:, tw.idx["hip_h"]]
    tol = cfg["analysis.cf_tolerance_m"]
    t_land = w.t0 + cfg["analysis.cf_end_frac"] * d
    plans = [p for p in s.plans if p.swing == w.index and p.controller == w.controller
             and w.t0 - 0.05 <= p.t <= w.t1]
    if plans:
        k, a = desired_joint_angles(plans, t, w.t0)
        w.cf_contact, w.cf_clearance_m = replay_contact(model, t, th, hh, k, a, t_land, tol)
    if w.controller == "reactive":
        bounds = [b for b in s.bounds if b.swing == w.index and w.t0 - 0.05 <= b.t <= w.t1]
        ref = minjerk_reference_angles(bounds, t, w.t0)
        if ref is not None:
            w.cf_minjerk_contact = replay_contact(model, t, th, hh, *ref, t_land, tol)[0]


def swing_records(sessions: list[Session], cfg: Mapping[str, Any]) -> list[Swing]:
    """Every complete swing of every session, with its per-swing quantities and trip flag."""
    model = LegModel(LegParams.from_config(cfg))
    out: list[Swing] = []
    for si, s in enumerate(sessions):
        truth_trips = s.has_truth or bool(s.trips)
        trips_by_swing: dict[int, list[str]] = {}
        for tr in s.trips:
            trips_by_swing.setdefault(tr.swing, []).append(tr.kind)
        for w in find_swings(s, si):
            w.landing_knee_deg = landing_knee_deg(s, w.t1)
            w.grf_integral_ns = grf_integral_ns(s, w.t0, w.t1, cfg["analysis.grf_source"],
                                                cfg["analysis.grf_end_margin_s"])
            w.mean_toe_m, w.mean_hip_m = toe_hip_means(s, w.t0, w.t1)
            if truth_trips:
                w.trip_kinds = trips_by_swing.get(w.index, [])
            else:
                w.trip_kinds = classify_trip(w, cfg)
            w.trip = bool(w.trip_kinds)
            counterfactual(s, w, model, cfg)
            out.append(w)
    return out


def classify_trip(w: Swing, cfg: Mapping[str, Any]) -> list[str]:
    """The rule for a session without truth: scuff by the load cell, toe strike by the landing knee."""
    kinds = []
    if w.grf_integral_ns > cfg["analysis.scuff_grf_integral_ns"]:
        kinds.append("scuff")
    if w.landing_knee_deg > cfg["analysis.toe_strike_knee_deg"] or w.end_kind == "toe_strike":
        kinds.append("toe_strike")
    return kinds


# ---------------------------------------------------------------- aggregates
def dist(values: Iterable[float]) -> dict[str, float | int | None]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return {"median": None, "p90": None, "n": 0}
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "n": int(len(v))}


def slope(x: Iterable[float], y: Iterable[float]) -> float | None:
    """Least-squares slope of y on x (None with fewer than 3 finite points or no spread in x)."""
    x = np.asarray(list(x), float)
    y = np.asarray(list(y), float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) < 3 or np.ptp(x) <= 0:
        return None
    xm = x - x.mean()
    return float(xm @ (y - y.mean()) / (xm @ xm))


def _rate(k: int, n: int) -> float | None:
    return k / n if n else None


def controller_block(swings: list[Swing], controller: str) -> dict[str, Any]:
    ws = [w for w in swings if w.controller == controller]
    trips = sum(w.trip for w in ws)
    cf = [w.cf_contact for w in ws if w.cf_contact is not None]
    block: dict[str, Any] = {
        "swings": len(ws),
        "trips": trips,
        "trip_rate": _rate(trips, len(ws)),
        "scuffs": sum("scuff" in w.trip_kinds for w in ws),
        "toe_strikes": sum("toe_strike" in w.trip_kinds for w in ws),
        "landing_knee_deg": dist(w.landing_knee_deg for w in ws),
        "swing_grf_integral_ns": dist(w.grf_integral_ns for w in ws),
        "toe_vs_hip_height_slope": slope([w.mean_hip_m for w in ws], [w.mean_toe_m for w in ws]),
        "counterfactual_trip_rate": _rate(sum(cf), len(cf)),
        "counterfactual_swings": len(cf),
    }
    if controller == "reactive":
        cm = [w.cf_minjerk_contact for w in ws if w.cf_minjerk_contact is not None]
        block["counterfactual_minjerk_trip_rate"] = _rate(sum(cm), len(cm))
    return block


def trip_reduction(minjerk_rate: float | None, reactive_rate: float | None) -> float | None:
    if minjerk_rate is None or reactive_rate is None or minjerk_rate <= 0:
        return None
    return 1.0 - reactive_rate / minjerk_rate


def planner_stats(sessions: list[Session]) -> dict[str, Any]:
    """Cycle time from ``plan/trajectory`` ``solve_ms`` of the planner's own cycles (status ok, soft or
    reused; fallbacks and the baseline solve nothing), QP failures and fallbacks
    (cumulative counters: the maximum per session, summed), and plan statuses."""
    ms = [p.solve_ms for s in sessions for p in s.plans if p.status in _SOLVED]
    ms = [x for x in ms if math.isfinite(x)]
    qp = fb = 0
    statuses: dict[str, int] = {}
    for s in sessions:
        qp_s = max((p.qp_failures for p in s.plans), default=0)
        fb_s = max((p.fallbacks for p in s.plans), default=0)
        for svc, st in s.statuses:
            if svc == "planning":
                qp_s = max(qp_s, int(st.counters.get("qp_failures", 0)))
                fb_s = max(fb_s, int(st.counters.get("fallbacks", 0)))
        qp += qp_s
        fb += fb_s
        for p in s.plans:
            statuses[p.status] = statuses.get(p.status, 0) + 1
    return {
        "plans": sum(len(s.plans) for s in sessions),
        "planner_cycles": len(ms),
        "cycle_ms_p50": float(np.percentile(ms, 50)) if ms else None,
        "cycle_ms_p99": float(np.percentile(ms, 99)) if ms else None,
        "qp_failures": qp,
        "fallbacks": fb,
        "statuses": dict(sorted(statuses.items())),
    }


def estimation_stats(sessions: list[Session], cfg: Mapping[str, Any], keep: dict | None = None) -> dict[str, Any]:
    """Heel/toe RMSE in swing (with LIDAR: the recorded estimate; without: re-estimated offline).

    Delegates to ``services.estimation.offline`` (the EKF engineer's API); null with a reason when it
    or the needed topics are missing.
    """
    out: dict[str, Any] = {"heel_toe_rmse_mm": None, "heel_toe_rmse_mm_no_lidar": None, "note": ""}
    if not any(s.has_truth for s in sessions):
        out["note"] = "no truth/leg in the recordings"
        return out
    try:
        from services.estimation import offline  # type: ignore
    except ImportError as e:
        out["note"] = f"services.estimation.offline not available ({e.name})"
        return out
    try:
        return offline_estimation(offline, sessions, cfg, keep)
    except Exception as e:  # noqa: BLE001 - another package's failure must not sink the whole analysis
        out["note"] = f"offline estimation failed: {type(e).__name__}: {e}"[:300]
        return out


def offline_estimation(offline, sessions: list[Session], cfg: Mapping[str, Any], keep: dict | None = None) -> dict[str, Any]:
    """Adapter to ``services.estimation.offline`` (see estimation_stats)."""
    from services.analysis import estimation_adapter

    return estimation_adapter.run(offline, sessions, cfg, keep)


def analyze(sessions: list[Session], cfg: Mapping[str, Any], *, estimation: bool = True,
            keep: dict | None = None) -> dict[str, Any]:
    """The ``analyze --json`` document: per controller blocks, trip_reduction, estimation, planner.
    ``keep`` collects by-products for the figures (the no-LIDAR re-estimate, and ``swings``: the swing
    records, whose counterfactual replays are most of the figures' cost if made again)."""
    swings = swing_records(sessions, cfg)
    if keep is not None:
        keep["swings"] = swings
    blocks = {c: controller_block(swings, c) for c in CONTROLLERS}
    truth = any(s.has_truth or s.trips for s in sessions)
    doc: dict[str, Any] = dict(blocks)
    doc["trip_reduction"] = trip_reduction(blocks["minjerk"]["trip_rate"], blocks["reactive"]["trip_rate"])
    doc["counterfactual_reduction"] = trip_reduction(blocks["minjerk"]["counterfactual_trip_rate"],
                                                     blocks["reactive"]["counterfactual_trip_rate"])
    doc["estimation"] = estimation_stats(sessions, cfg, keep) if estimation else {
        "heel_toe_rmse_mm": None, "heel_toe_rmse_mm_no_lidar": None, "note": "not computed"}
    doc["planner"] = planner_stats(sessions)
    doc["trip_source"] = "truth/trips" if truth else "load cell + landing knee (no truth)"
    doc["sessions"] = [{"name": s.name, "rig": s.rig, "swings": sum(1 for w in swings if w.session == i),
                        "truncated": s.truncated, "undecodable": s.undecodable}
                       for i, s in enumerate(sessions)]
    return doc


def swings_table(swings: list[Swing]) -> list[dict[str, Any]]:
    return [asdict(w) for w in swings]
