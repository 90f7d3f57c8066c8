"""Forecast accuracy on recorded (or synthetic) swings: the numbers behind ``swingsafe eval-gp``.

For every swing, at each 10 ms tick of swing time from toe-off (the service's
100 Hz), the conditioning samples are the last ≤ 10 poses taken as the service
takes them (:class:`~services.prediction.scheduler.ForecastScheduler`): the
first pose at or after each tick, actual times and values, no interpolation.  From the newest of them ("now") the forecast at now + h is
compared with the measured pose at now + h (linear interpolation between the
samples around it), for each horizon h that ends inside the swing.  Three
forecasts are scored:

* ``conditioned``: eq. 26 on the conditioning samples;
* ``unconditioned``: the GP mean of eq. 24 alone;
* ``hold``: the last measured value held constant.
"""
from __future__ import annotations

import math

import numpy as np

from services.prediction.hip_predictor import HipPredictor

METHODS = ("conditioned", "unconditioned", "hold")
DEG = 180.0 / math.pi


def conditioning_sets(t: np.ndarray, rate_hz: float = 100.0, max_conditioning: int = 10):
    """Indices into the swing's poses of each forecast's conditioning samples, as the service picks them."""
    dt = 1.0 / rate_hz
    ticks = np.arange(0, math.floor(t[-1] / dt + 1e-9) + 1) * dt
    idx = np.searchsorted(t, ticks - 1e-9, side="left")          # first pose at or after each tick
    idx = np.unique(idx[idx < t.size])                           # after a gap one pose serves one tick
    for j in range(idx.size):
        yield idx[max(0, j - max_conditioning + 1): j + 1]


def evaluate(pred: HipPredictor, swings, horizons_s=(0.05, 0.1, 0.2), rate_hz: float = 100.0,
             max_conditioning: int = 10, trip_flags=None) -> dict:
    """RMSE per group (``all``, and ``trip`` / ``normal`` when ``trip_flags`` is given), output,
    horizon and method.  ``swings``: (t_s, thigh_rad, hip_height_m) tuples."""
    H = np.asarray(horizons_s, float)
    groups = ["all"] + (["trip", "normal"] if trip_flags is not None else [])
    # squared-error sums: [group][output 0/1][horizon][method]
    se = {g: np.zeros((2, H.size, len(METHODS))) for g in groups}
    cnt = {g: np.zeros(H.size, int) for g in groups}
    n_fc = 0
    for i, (t, a, h) in enumerate(swings):
        t, a, h = (np.asarray(v, float) for v in (t, a, h))
        gs = ["all"]
        if trip_flags is not None:
            gs.append("trip" if trip_flags[i] else "normal")
        for sel in conditioning_sets(t, rate_hz, max_conditioning):
            now = t[sel[-1]]
            ok = now + H <= t[-1] + 1e-12
            if not np.any(ok):
                continue
            tf = now + H[ok]
            truth = np.stack([np.interp(tf, t, a), np.interp(tf, t, h)])
            f = pred.forecast(t[sel], a[sel], h[sel], tf)
            u = pred.unconditioned(tf)
            n_fc += 1
            est = (np.stack([f.thigh_mean, f.height_mean]), np.stack([u.thigh_mean, u.height_mean]),
                   np.array([[a[sel[-1]]], [h[sel[-1]]]]))
            for g in gs:
                cnt[g][ok] += 1
                for m, e in enumerate(est):
                    se[g][:, ok, m] += (e - truth) ** 2
    out = {"horizons_ms": [round(1e3 * x) for x in H], "forecasts": n_fc, "groups": {}}
    for g in groups:
        res = {}
        for k, (name, unit) in enumerate((("thigh_angle_deg", DEG), ("hip_height_mm", 1e3))):
            per_h = {}
            for j, hms in enumerate(out["horizons_ms"]):
                n = int(cnt[g][j])
                per_h[str(hms)] = {"n": n, **{m: (float(unit * math.sqrt(se[g][k, j, mi] / n)) if n else None)
                                              for mi, m in enumerate(METHODS)}}
            res[name] = per_h
        out["groups"][g] = res
    return out


def format_table(report: dict) -> str:
    """The eval-gp table: RMSE per output and horizon, conditioned vs unconditioned vs hold."""
    lines = []
    for g, res in report["groups"].items():
        lines.append(f"[{g}]")
        lines.append(f"{'output':<18}{'horizon':>8}{'n':>7}{'conditioned':>13}{'unconditioned':>15}{'hold':>9}")
        for name, per_h in res.items():
            for hms, r in per_h.items():
                vals = ["—" if r[m] is None else f"{r[m]:.3f}" for m in METHODS]
                lines.append(f"{name:<18}{hms + ' ms':>8}{r['n']:>7}{vals[0]:>13}{vals[1]:>15}{vals[2]:>9}")
    return "\n".join(lines)
