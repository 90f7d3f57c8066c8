"""``swingsafe gait check CSV``: is this user's gait one the rig and the baseline can walk? (issue 14)

Reports the file's stride statistics, what :mod:`services.acquisition.gait_fit` fits to it (thigh
offset, leg lengths, swing timing) and the minimum-jerk profile tuned to it
(:mod:`services.acquisition.baseline_tune`: knee peak and its time, when the knee extends, ankle peak and
its time, swing rule), the kinematic check of the tuned baseline against the recorded hip (the toe/heel
clearance of the worst stride) beside the untuned one's (the thesis' shape with the same fit), and a short walk of the rig with the
minimum-jerk baseline and no trip elicitation (``--seconds``, default 30): how many swings tripped,
the landing knee, the peak knee.  A gait that cannot be walked gets a warning naming the reason; the
same warnings are printed when ``simulate`` or ``experiment`` is given the file.  Exit code 0 when the
baseline walks it cleanly (≤ 2 % tripped swings), 1 when it does not; a bad file is a user error (2).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from services.common.errors import UserError

HELP = "check a user-gait CSV: stride statistics, the rig fitted to it, whether the baseline walks it cleanly"
CLEAN_TRIP_RATE = 0.02


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="gait_command", metavar="SUBCOMMAND")
    c = sub.add_parser("check", help="stride statistics, fitted rig, a short baseline walk without elicitation")
    c.add_argument("csv", metavar="CSV", help="user-gait CSV (ARCHITECTURE.md format)")
    c.add_argument("--seconds", type=float, default=30.0, help="length of the baseline walk (default 30 s; 0 = none)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--json", action="store_true", help="print the report as JSON")


def check(cfg, csv: str | Path, seconds: float = 30.0, seed: int = 0) -> dict:
    """The report (a dict); pure apart from the short rig walk."""
    from services.acquisition import gait_fit

    cfg = cfg.copy()
    cfg.update({"gait.user_gait_csv": str(csv), "rig.seed": seed, "trip.enabled": False, "rig.controller": "minjerk"})
    res = gait_fit.apply_fit(cfg, csv)
    f = res["fit"]
    rep = {"csv": str(csv), "strides": f.strides, "stride_s": round(f.stride_s, 3), "cadence_hz": round(1 / f.stride_s, 3),
           "stance_s": round(f.stance_s, 3), "swing_s": round(f.swing_s, 3), "stance_frac": round(f.stance_frac, 3),
           "thigh_range_deg": [round(x, 1) for x in f.thigh_range_deg], "hip_excursion_m": round(f.hip_excursion_m, 4),
           "fitted": res["applied"], "kept": res["kept"], "fit_summary": f.summary(),
           "clearance": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in f.clearance.items()},
           "clearance_unfitted": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in f.clearance_unfitted.items()},
           "clearance_untuned": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in f.clearance_untuned.items()},
           "tuned": f.tuned, "profile": f.profile_label(), "profiles_evaluated": f.profiles_evaluated,
           "warnings": list(res["warnings"]), "walk": None}
    if seconds > 0:
        from services.acquisition.calibrate_trips import run_minjerk

        w = run_minjerk(cfg, seconds / 60.0)
        rep["walk"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in w.items()}
        if w["swings"] and w["trip_rate"] > CLEAN_TRIP_RATE:
            c = f.clearance
            rep["warnings"].append(
                f"the baseline tripped on {w['tripped_swings']} of {w['swings']} swings without elicitation "
                f"({w['scuffs']} scuffs, {w['toe_strikes']} toe strikes); closest approach in the kinematic check: "
                f"hip {c['hip_m']:.3f} m at {100 * c['swing_frac']:.0f}% of swing where the leg needs {c['needs_hip_m']:.3f} m")
    rep["walks_cleanly"] = bool(rep["walk"] is None or rep["walk"]["trip_rate"] <= CLEAN_TRIP_RATE) and not res["warnings"]
    return rep


def format_report(r: dict) -> str:
    c = r["clearance"]
    lines = [f"{r['csv']}: {r['strides']} strides, {r['stride_s']:.2f} s ({r['cadence_hz']:.2f} strides/s), "
             f"stance {100 * r['stance_frac']:.0f}% ({r['stance_s']:.2f} s), swing {r['swing_s']:.2f} s",
             f"  thigh {r['thigh_range_deg'][0]:+.1f}° … {r['thigh_range_deg'][1]:+.1f}°, hip excursion (p5–p95) "
             f"{100 * r['hip_excursion_m']:.1f} cm",
             f"  fitted: {r['fit_summary']}"]
    if r["kept"]:
        lines.append("  kept as set: " + ", ".join(f"{k}={v}" for k, v in r["kept"].items()))
    if r.get("tuned"):
        lines.append(f"  tuned baseline profile ({r['profiles_evaluated']} profiles searched): {r['profile']}, swing "
                     f"{r['fitted'].get('minjerk.swing_fraction', float('nan')):.2f} × stance")
    u = r.get("clearance_untuned") or {}
    lines.append(f"  baseline clearance (kinematic, worst stride): {1000 * c['clearance_m']:.0f} mm at "
                 f"{100 * c['swing_frac']:.0f}% of swing (p10 over strides {1000 * c['p10_clearance_m']:.0f} mm)"
                 + (f"; untuned (thesis profile, same fit): {1000 * u['clearance_m']:.0f} mm at "
                    f"{100 * u['swing_frac']:.0f}% of swing, touching in {u['strides_touching']} of {u['strides']} strides"
                    if r.get("tuned") and u else "")
                 + f"; unfitted: {1000 * r['clearance_unfitted']['clearance_m']:.0f} mm, touching in "
                 f"{r['clearance_unfitted']['strides_touching']} of {r['clearance_unfitted']['strides']} strides")
    w = r["walk"]
    if w:
        lines.append(f"  baseline walk, no elicitation: {w['tripped_swings']} of {w['swings']} swings tripped "
                     f"({100 * w['trip_rate']:.1f}%), landing knee median {w.get('landing_knee_median_deg', float('nan')):.1f}°, "
                     f"peak knee median {w.get('peak_knee_median_deg', float('nan')):.1f}°")
    for x in r["warnings"]:
        lines.append(f"  WARNING: {x}")
    lines.append("  walks cleanly" if r["walks_cleanly"] else "  does NOT walk cleanly")
    return "\n".join(lines)


def run(args, cfg) -> int:
    if getattr(args, "gait_command", None) != "check":
        raise UserError("swingsafe gait: expected a subcommand: check CSV")
    if not Path(args.csv).exists():
        raise UserError(f"{args.csv}: no such file")
    if not (args.seconds >= 0):
        raise UserError(f"--seconds {args.seconds}: must be ≥ 0")
    r = check(cfg, args.csv, args.seconds, args.seed)
    if args.json:
        json.dump(r, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        print(format_report(r))
    return 0 if r["walks_cleanly"] else 1
