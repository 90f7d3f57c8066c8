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
