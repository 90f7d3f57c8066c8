"""Fig. 4 (knee, ankle) and Fig. 3 (thigh angle, hip height) live, as uPlot charts.

Every chart has one x axis (swing time, s).  Series sampled at other times are put on a common
grid (a uniform grid plus the exact times that are drawn as dots) by :func:`interp_nan`; NaN
means "no value here".  Series counts are fixed (regions go into a fixed number of slots), so an
update only sends new data and the browser never rebuilds a chart.
"""
from __future__ import annotations

import math

import numpy as np
import viser.uplot as uplot

from web.state import H_ANKLE, H_HIPH, H_KNEE, H_T, H_THIGH, LabView

N_GRID = 61
PATH_SLOTS = 3        # regions on the Dijkstra path (green)
OTHER_SLOTS = 3       # regions off the path (red)
NAN = math.nan

TOE = "#8e44ad"       # purple, as the paper
HEEL = "#e0a800"      # yellow
PLAN = "#d62728"      # red
MINJERK = "#1f77b4"   # blue
MEASURED = "#111111"
QP = "#888888"
GREEN = "rgba(40, 167, 69, 0.22)"
RED = "rgba(220, 53, 69, 0.18)"
FORECAST = "#1f77b4"
BAND = "rgba(31, 119, 180, 0.20)"


def interp_nan(xg: np.ndarray, xs, ys) -> np.ndarray:
    """Linear interpolation of (xs, ys) onto xg; NaN outside xs and across any NaN sample."""
    xs = np.asarray(xs, float)
    ys = np.asarray(ys, float)
    out = np.full(xg.shape, NAN)
    n = min(xs.size, ys.size)
    if n == 0:
        return out
    xs, ys = xs[:n], ys[:n]
    ok = np.isfinite(ys) & np.isfinite(xs)
    if ok.sum() == 0:
        return out
    if n == 1:
        out[np.abs(xg - xs[0]) < 1e-9] = ys[0]
        return out
    yi = np.interp(xg, xs[ok], ys[ok], left=NAN, right=NAN)
    j = np.clip(np.searchsorted(xs, xg, side="right") - 1, 0, n - 1)
    j1 = np.minimum(j + 1, n - 1)
    exact = np.abs(xg - xs[j]) < 1e-9
    bad = ~(ok[j] & (ok[j1] | exact))
    yi[bad] = NAN
    yi[(xg < xs[0]) | (xg > xs[-1])] = NAN
    return yi


def place(xg: np.ndarray, xs, ys) -> np.ndarray:
    """Values at exactly the grid points equal to xs (dots), NaN elsewhere."""
    out = np.full(xg.shape, NAN)
    xs = np.asarray(xs, float)
    ys = np.asarray(ys, float)
    n = min(xs.size, ys.size)
    if n:
        idx = np.clip(np.searchsorted(xg, xs[:n]), 0, xg.size - 1)
        hit = np.abs(xg[idx] - xs[:n]) < 1e-9
        out[idx[hit]] = ys[:n][hit]
    return out


def spline_deg(spline, t: np.ndarray) -> np.ndarray:
    """A :class:`schemas.messages.Spline` (degrees) at swing times t; NaN outside its knots."""
    k = np.asarray(spline.knots_s, float)
    c = np.asarray(spline.coeffs, float).reshape(-1, 6)
    out = np.full(t.shape, NAN)
    if k.size < 2 or c.shape[0] != k.size - 1:
        return out
    inside = (t >= k[0]) & (t <= k[-1])
    i = np.clip(np.searchsorted(k, t[inside], side="right") - 1, 0, c.shape[0] - 1)
    tau = (t[inside] - k[i]) / (k[i + 1] - k[i])
    p = np.zeros(tau.shape)
    for j in range(5, -1, -1):        # Horner over τ
        p = p * tau + c[i, j]
    out[inside] = p
    return out


# ---------------------------------------------------------------------- data builders (pure)

def _swing_for(view: LabView, index: int | None):
    for sw in (view.current, view.last):
        if sw is not None and (index is None or sw.index == index):
            return sw
    return view.current


def joint_series(view: LabView, joint: str) -> tuple[np.ndarray, ...]:
    """Data of a Fig. 4 panel for ``knee`` or ``ankle``, in the order of :func:`joint_series_config`."""
    b, tr = view.bounds, view.trajectory
    index = tr.swing if tr is not None else (b.swing if b is not None else None)
    sw = _swing_for(view, index)
    hist = sw.array() if sw is not None else np.zeros((0, 11))
    ts = hist[:, H_T] - sw.t0 if sw is not None else np.zeros(0)
    meas = hist[:, H_KNEE if joint == "knee" else H_ANKLE]
    end = 0.0
    if tr is not None:
        end = max(end, tr.swing_duration_s, getattr(tr, joint).knots_s[-1] if getattr(tr, joint).knots_s else 0.0)
    if b is not None and b.sample_s:
        end = max(end, b.sample_s[-1])
    if ts.size:
        end = max(end, float(ts[-1]))
    end = end if end > 0 else 0.5
    xs = [np.linspace(0.0, end, N_GRID)]
    if b is not None:
        xs.append(np.asarray(b.sample_s, float))
    xg = np.unique(np.concatenate(xs))
    cols = [xg]
    if b is not None:
        jb = getattr(b, joint)
        s = b.sample_s
        for arr in (jb.toe_lower, jb.toe_upper, jb.heel_lower, jb.heel_upper):
            cols.append(interp_nan(xg, s, arr))
        on = [i for i in jb.path if 0 <= i < len(jb.region_lower)]
        off = [i for i in range(len(jb.region_lower)) if i not in set(on)]
        for group, slots in ((on, PATH_SLOTS), (off, OTHER_SLOTS)):
            for k in range(slots):
                if k < len(group):
                    r = group[k]
                    cols.append(interp_nan(xg, s, jb.region_upper[r]))
                    cols.append(interp_nan(xg, s, jb.region_lower[r]))
                else:
                    cols += [np.full(xg.shape, NAN), np.full(xg.shape, NAN)]
        cols.append(interp_nan(xg, s, jb.lower))
        cols.append(interp_nan(xg, s, jb.upper))
        mj = b.minjerk_knee_deg if joint == "knee" else b.minjerk_ankle_deg
        minjerk = interp_nan(xg, s, mj) if mj else np.full(xg.shape, NAN)
    else:
        cols += [np.full(xg.shape, NAN) for _ in range(4 + 2 * (PATH_SLOTS + OTHER_SLOTS) + 2)]
        minjerk = np.full(xg.shape, NAN)
    planned = spline_deg(getattr(tr, joint), xg) if tr is not None else np.full(xg.shape, NAN)
    if tr is not None and tr.controller == "minjerk" and not np.isfinite(minjerk).any():
        minjerk = planned
    cols += [planned, minjerk, interp_nan(xg, ts, meas)]
    return tuple(np.ascontiguousarray(c, dtype=np.float64) for c in cols)


def hip_series(view: LabView, what: str) -> tuple[np.ndarray, ...]:
    """Data of a Fig. 3 panel for ``thigh`` or ``height``: x, measured, conditioning, mean, mean+2σ, mean−2σ."""
    p = view.predict
    index = p.swing if p is not None else None
    sw = _swing_for(view, index)
    hist = sw.array() if sw is not None else np.zeros((0, 11))
    ts = hist[:, H_T] - sw.t0 if sw is not None else np.zeros(0)
    meas = hist[:, H_THIGH if what == "thigh" else H_HIPH]
    end = float(ts[-1]) if ts.size else 0.0
    if p is not None and p.horizon_s:
        end = max(end, p.horizon_s[-1])
    end = end if end > 0 else 0.5
    xs = [np.linspace(0.0, end, N_GRID)]
    if p is not None:
        xs += [np.asarray(p.cond_time_s, float), np.asarray(p.horizon_s, float)]
    xg = np.unique(np.concatenate(xs))
    if p is not None:
        mean = np.asarray(p.thigh_angle_deg if what == "thigh" else p.hip_height_m, float)
        std = np.asarray(p.thigh_angle_std if what == "thigh" else p.hip_height_std, float)
        n = min(mean.size, std.size, len(p.horizon_s))
        h = np.asarray(p.horizon_s, float)[:n]
        m = interp_nan(xg, h, mean[:n])
        up = interp_nan(xg, h, mean[:n] + 2 * std[:n])
        lo = interp_nan(xg, h, mean[:n] - 2 * std[:n])
        cond = place(xg, p.cond_time_s, p.cond_thigh_angle_deg if what == "thigh" else p.cond_hip_height_m)
    else:
        m = up = lo = cond = np.full(xg.shape, NAN)
    cols = (xg, interp_nan(xg, ts, meas), cond, m, up, lo)
    return tuple(np.ascontiguousarray(c, dtype=np.float64) for c in cols)


# ---------------------------------------------------------------------- chart configuration

def _line(label, stroke, width=1.5, dash=None, **kw) -> uplot.Series:
    s: dict = {"label": label, "stroke": stroke, "width": width, "points": {"show": False}}
    if dash:
        s["dash"] = dash
    s.update(kw)
    return s  # type: ignore[return-value]


def joint_series_config(joint: str) -> tuple[tuple, tuple]:
    """(series, bands) of a Fig. 4 panel."""
    series: list = [{"label": "swing time (s)"}]
    series += [_line("toe lower", TOE, 1.2, [6, 3]), _line("toe upper", TOE, 1.2, [2, 2]),
               _line("heel lower", HEEL, 1.2, [6, 3]), _line("heel upper", HEEL, 1.2, [2, 2])]
    bands = []
    for group, slots, fill, edge in (("path", PATH_SLOTS, GREEN, "rgba(40,167,69,0.6)"),
                                     ("other", OTHER_SLOTS, RED, "rgba(220,53,69,0.5)")):
        for k in range(slots):
            i = len(series)
            series += [_line(f"{group} region {k} upper", edge, 0.5), _line(f"{group} region {k} lower", edge, 0.5)]
            bands.append({"series": (i, i + 1), "fill": fill})
    series += [_line("QP lower", QP, 1.0, [4, 4]), _line("QP upper", QP, 1.0, [4, 4]),
               _line("planned", PLAN, 2.5), _line("min-jerk", MINJERK, 1.8),
               _line(f"measured {joint}", MEASURED, 2.0)]
    return tuple(series), tuple(bands)


def hip_series_config(what: str) -> tuple[tuple, tuple]:
    unit = "deg" if what == "thigh" else "m"
    series = (
        {"label": "swing time (s)"},
        _line(f"measured ({unit})", MEASURED, 2.0),
        {"label": "last 10 conditioning", "stroke": "transparent", "width": 1,
         "points": {"show": True, "size": 7, "stroke": MEASURED, "fill": MEASURED}},
        _line("forecast mean", FORECAST, 2.0),
        _line("+2σ", "rgba(31,119,180,0.5)", 0.8),
        _line("−2σ", "rgba(31,119,180,0.5)", 0.8),
    )
    return series, ({"series": (4, 5), "fill": BAND},)


# fixed y ranges: stable axes for the clinician, and uPlot's auto-range does not survive NaN gaps
Y_RANGE = {"knee": (-10.0, 100.0), "ankle": (-35.0, 30.0), "thigh": (-40.0, 50.0), "height": (0.55, 1.15)}

JOINT_KEY = ("<small><b>Fig. 4 live</b> — <span style='color:%s'>planned</span>, "
             "<span style='color:%s'>min-jerk</span>, <b>measured</b>, <span style='color:%s'>toe</span> / "
             "<span style='color:%s'>heel</span> IK bounds (dashed lower, dotted upper), chosen regions "
             "<span style='color:#28a745'>green</span>, others <span style='color:#dc3545'>red</span>, "
             "QP bounds grey dashed</small>") % (PLAN, MINJERK, TOE, HEEL)
HIP_KEY = ("<small><b>Fig. 3 live</b> — <b>measured</b> so far, ● last 10 conditioning samples, "
           "<span style='color:%s'>forecast mean ± 2σ</span></small>") % FORECAST


class Panels:
    """The four charts, updated at each replan but no faster than ``panel_hz``."""

    def __init__(self, gui, order: float = 10.0):
        self.gui = gui
        self.handles = {}
        self.key = gui.add_html(JOINT_KEY, order=order)
        for k, joint in enumerate(("knee", "ankle")):
            series, bands = joint_series_config(joint)
            self.handles[joint] = gui.add_uplot(
                data=joint_series(LabView(), joint), series=series, bands=bands,
                title=f"{joint} angle (deg) vs swing time",
                scales={"x": {"time": False}, "y": {"range": Y_RANGE[joint]}},
                legend={"show": False}, cursor={"show": False}, aspect=1.6, order=order + 1 + k)
        self.hip_key = gui.add_html(HIP_KEY, order=order + 3)
        for k, (what, title) in enumerate((("thigh", "thigh angle (deg) vs swing time"),
                                           ("height", "hip height (m) vs swing time"))):
            series, bands = hip_series_config(what)
            self.handles[what] = gui.add_uplot(
                data=hip_series(LabView(), what), series=series, bands=bands, title=title,
                scales={"x": {"time": False}, "y": {"range": Y_RANGE[what]}}, legend={"show": False},
                cursor={"show": False},
                aspect=1.8, order=order + 4 + k)
        self._version = -1
        self.updates = 0

    def update(self, view: LabView) -> bool:
        """Send new data if anything the panels show changed; returns whether it did."""
        if view.panel_version == self._version:
            return False
        for joint in ("knee", "ankle"):
            self.handles[joint].data = joint_series(view, joint)
        for what in ("thigh", "height"):
            self.handles[what].data = hip_series(view, what)
        self._version = view.panel_version       # only once all four went out (a failure retries)
        self.updates += 1
        return True
