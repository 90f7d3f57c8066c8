"""Measure the minimum-jerk trip rate of the rig, with and without trip elicitation.

    python -m services.acquisition.calibrate_trips [--minutes 1] [--seeds 1 2 3 4 5] [--set key=value ...]

This is how the ``trip.*`` defaults were chosen: the rig runs with the
minimum-jerk baseline (:class:`services.planning.minjerk.MinJerkPlanner`, the
same object the planning node uses, sampled every millisecond), and a swing
counts as tripped when the truth detector reported a scuff or a toe strike in
it.  The target is 30–50% of elicited swings (the paper's baseline: ≈ 44%)
and under 2% without elicitation.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np


class MinJerkDriver:
    """The baseline as a rig command callback: planned at toe-off from the measured joint state."""

    def __init__(self, rig, planner=None):
        from services.planning.minjerk import MinJerkPlanner

        self.rig = rig
        self.mj = planner or MinJerkPlanner()
        self.swing = -1

    def __call__(self, swing_time: float):
        rig = self.rig
        if self.swing != rig.swing_index:
            p = self.mj.plan(self.mj.swing_duration(rig.last_stance_s), rig.knee, rig.knee_vel, rig.ankle, rig.ankle_vel)
            g = np.arange(0.0, 1.5, 1e-3)
            self.arr = (p.knee.eval(g), p.knee.eval(g, 1), p.ankle.eval(g), p.ankle.eval(g, 1))
            self.swing = rig.swing_index
        i = min(int(round(swing_time * 1e3)), 1499)
        a = self.arr
        return float(a[0][i]), float(a[1][i]), float(a[2][i]), float(a[3][i])


def run_minjerk(cfg, minutes: float) -> dict:
    from services.acquisition.node import build_rig

    from services.planning.minjerk import MinJerkPlanner

    rig = build_rig(cfg)
    # the configured baseline (minjerk.*, e.g. fitted to a user by gait_fit), as the planning node plans it
    drive = MinJerkDriver(rig, MinJerkPlanner.from_config(cfg))
    landing_knee, peak_knee = [], []
    peak = 0.0
    try:
        for _ in range(int(round(minutes * 60_000))):
            rig.step(drive)
            if rig.phase == "swing":
                peak = max(peak, rig.knee)
            ev, _ = rig.drain()
            for e in ev:
                if e.kind in ("heel_strike", "toe_strike"):
                    landing_knee.append(np.degrees(rig.knee))
                    peak_knee.append(np.degrees(peak))
                    peak = 0.0
    finally:
        rig.close()
    c = rig.counts
    nan = float("nan")
    return {"swings": c["swings"], "tripped_swings": c["tripped_swings"],
            "trip_rate": c["tripped_swings"] / max(c["swings"], 1), "scuffs": c["scuffs"],
            "toe_strikes": c["toe_strikes"],
            "landing_knee_p90_deg": float(np.percentile(landing_knee, 90)) if landing_knee else nan,
            "landing_knee_median_deg": float(np.median(landing_knee)) if landing_knee else nan,
            "peak_knee_median_deg": float(np.median(peak_knee)) if peak_knee else nan}


TARGET_RATE = (0.40, 0.50)     # the paper's baseline tripped on ≈ 4 in 10 elicited swings (109 in 10 × 1 min)
_DEPTH_KEYS = ("trip.depth_mean_m", "trip.depth_sd_m", "trip.depth_max_m")


def calibrate_depth(cfg, minutes: float = 1.0, target: tuple[float, float] = TARGET_RATE, seed: int | None = None,
                    iterations: int = 7, lo: float = 0.1, hi: float = 4.0, say=None) -> dict:
    """The elicitation depth at which this user's baseline trips on ``target`` of the elicited swings (issue 22).

    The configured drop distribution (``trip.depth_*``) is scaled by one factor ``k`` (mean, standard deviation
    and largest drop together); with the rig's seed fixed every swing draws the same drop for every ``k``, only
    deeper or shallower, so the trip rate rises with ``k`` and a bisection on log k finds the target.  Each
    evaluation is a ``minutes`` walk of the rig with the configured (tuned) minimum-jerk baseline and
    elicitation.  Returns {"scale", "depth_mean_m", "depth_sd_m", "depth_max_m", "baseline_trip_rate", "swings",
    "in_target", "evaluations": [...], "note"}; the caller sets the depth keys (:func:`apply_depth`).
    """
    base = {k: float(cfg[k]) for k in _DEPTH_KEYS}
    evals: list[dict] = []

    def rate(k: float) -> dict:
        c = cfg.copy()
        c.update({"trip.enabled": True, "rig.controller": "minjerk", **({"rig.seed": seed} if seed is not None else {}),
                  "trip.depth_mean_m": base["trip.depth_mean_m"] * k, "trip.depth_sd_m": base["trip.depth_sd_m"] * k,
                  "trip.depth_max_m": min(base["trip.depth_max_m"] * k, 0.2)})
        r = run_minjerk(c, minutes)
        e = {"scale": round(k, 4), "depth_mean_m": round(base["trip.depth_mean_m"] * k, 4), "swings": r["swings"],
             "tripped_swings": r["tripped_swings"], "trip_rate": round(r["trip_rate"], 4)}
        evals.append(e)
        if say is not None:
            say(f"    depth {1000 * e['depth_mean_m']:.1f} mm: baseline tripped {e['tripped_swings']}/{e['swings']}")
        return e

    mid = 0.5 * (target[0] + target[1])
    a, b = math.log(lo), math.log(hi)
    best = rate(1.0)
    x = 0.0
    for _ in range(iterations):
        if target[0] <= best["trip_rate"] <= target[1]:
            break
        e = evals[-1]
        if e["trip_rate"] < target[0]:
            a = x
        else:
            b = x
        x = 0.5 * (a + b)
        e = rate(math.exp(x))
        if abs(e["trip_rate"] - mid) < abs(best["trip_rate"] - mid):
            best = e
    k = best["scale"]
    ok = target[0] <= best["trip_rate"] <= target[1]
    note = "" if ok else (
        f"the baseline's trip rate could not be brought into {100 * target[0]:.0f}–{100 * target[1]:.0f}% "
        f"(closest {100 * best['trip_rate']:.0f}% at {1000 * best['depth_mean_m']:.1f} mm mean depth, scale "
        f"{k:g} of {lo:g}–{hi:g})")
    return {"scale": k, "depth_mean_m": base["trip.depth_mean_m"] * k, "depth_sd_m": base["trip.depth_sd_m"] * k,
            "depth_max_m": min(base["trip.depth_max_m"] * k, 0.2), "baseline_trip_rate": best["trip_rate"],
            "swings": best["swings"], "in_target": ok, "target": list(target), "minutes": minutes,
            "evaluations": evals, "note": note}


def apply_depth(cfg, cal: dict) -> None:
    """Set the calibrated depth distribution in ``cfg``."""
    cfg.update({"trip.depth_mean_m": round(cal["depth_mean_m"], 5), "trip.depth_sd_m": round(cal["depth_sd_m"], 5),
                "trip.depth_max_m": round(cal["depth_max_m"], 5)})


def main(argv=None) -> int:
    from services.common.config import Config

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--set", action="append", default=[], dest="sets")
    args = ap.parse_args(argv)
    out = {}
    for elicit in (False, True):
        rows = []
        for seed in args.seeds:
            cfg = Config.load(None, args.sets)
            cfg.update({"rig.seed": seed, "trip.enabled": elicit, "rig.controller": "minjerk"})
            r = run_minjerk(cfg, args.minutes)
            r["seed"] = seed
            rows.append(r)
            print(json.dumps({"elicitation": elicit, **r}), file=sys.stderr)
        sw = sum(r["swings"] for r in rows)
        tr = sum(r["tripped_swings"] for r in rows)
        out["elicited" if elicit else "normal"] = {"swings": sw, "tripped_swings": tr, "trip_rate": tr / max(sw, 1),
                                                  "per_seed": [round(r["trip_rate"], 3) for r in rows]}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
