"""The experiment protocol on every gait of the family (issues 14, 22): does the system hold for users it was not tuned on?

    .venv/bin/python -m bench.bench_users [--gaits NAME ...] [--minutes 1] [--training-min 1] [--trials 1]
                                          [--baseline-min 1] [--seed 7] [--out DIR] [--no-trials] [--data DIR]
                                          [--calibrate-min 0.5] [--ladder-swings 40]

Per gait (:mod:`services.acquisition.gait_family`; members derived from the reference data are skipped unless
``--data DIR`` names that folder):

1. its CSV is written to ``DIR/<name>.csv`` and the rig fitted to it, the baseline tuned to it
   (:func:`services.acquisition.gait_fit.apply_fit`, as ``simulate`` and ``experiment`` do): the kinematic
   clearance tuned and untuned;
2. **baseline without elicitation**: the rig with the tuned minimum-jerk baseline for ``--baseline-min``
   minutes (:func:`services.acquisition.calibrate_trips.run_minjerk`): tripped swings, landing knee, peak knee;
3. the protocol of ``swingsafe experiment`` (:func:`services.analysis.protocol.experiment`), short: the training
   walk (``--training-min``, lengthened if too few swings are clean), the GP, the elicitation depth calibrated
   to the user (``--calibrate-min`` per depth tried), ``--trials`` trial(s) of ``--minutes``, the analysis
   (trip rates and reduction, the EKF's heel/toe RMSE in swing with the LIDAR, landing knee, planner statuses),
   the trip ladder over ``--ladder-swings`` elicited swings (``avoidable_trip_rate``,
   ``reactive_avoided_of_avoidable``, the rungs); and the median peak swing knee flexion per controller.

The table has a column per goal of issue 22 and a ``misses`` column; held-out members (``late-low-*``) come last.

Writes ``DIR/users.json`` and ``DIR/users.md`` (the table) and prints the table.  Heavy: run it through
the machine's one-heavy-job queue (``one-at-a-time``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

GOALS = {"baseline_trip_rate": 0.02, "trip_reduction": 0.90, "ekf_rmse_mm": 10.0, "landing_knee_deg": (0.0, 4.0),
         "peak_knee_vs_minjerk_deg": 10.0, "avoided_of_avoidable": 0.95}


def _peak_knees(sessions) -> dict[str, float]:
    from services.analysis.metrics import find_swings

    out: dict[str, list[float]] = {}
    for si, s in enumerate(sessions):
        if not s.has_truth:
            continue
        for w in find_swings(s, si):
            k = s.truth.window(w.t0, w.t1)["knee_deg"]
            if len(k):
                out.setdefault(w.controller, []).append(float(np.max(k)))
    return {c: float(np.median(v)) for c, v in out.items()}


def run_gait(name: str, csv: Path, out: Path, args, say, held_out: bool = False) -> dict:
    from services.acquisition.calibrate_trips import run_minjerk
    from services.acquisition.gait_fit import apply_fit
    from services.common.config import Config

    row: dict = {"gait": name, "held_out": held_out}
    cfg = Config.load(None, args.set)
    cfg.update({"gait.user_gait_csv": str(csv), "rig.seed": args.seed})
    fit = apply_fit(cfg, csv, say=lambda m: say(f"  {m}"))
    f = fit["fit"]
    row["fit"] = f.summary()
    row["warnings"] = fit["warnings"]
    row["clearance_mm"] = {"tuned": round(1000 * f.clearance["clearance_m"], 1),
                           "untuned": round(1000 * f.clearance_untuned["clearance_m"], 1)}
    t0 = time.perf_counter()
    c = cfg.copy()
    c.update({"rig.controller": "minjerk", "trip.enabled": False})
    b = run_minjerk(c, args.baseline_min)
    row["baseline"] = b
    say(f"  baseline, no elicitation: {b['tripped_swings']}/{b['swings']} tripped, landing knee "
        f"{b['landing_knee_median_deg']:.1f}°, peak knee {b['peak_knee_median_deg']:.1f}° ({time.perf_counter() - t0:.0f} s)")
    if args.no_trials:
        return row
    from services.analysis.analyze_cmd import load_sessions
    from services.analysis.protocol import experiment

    d = out / name
    t0 = time.perf_counter()
    c = Config.load(None, args.set)     # the protocol fits (and tunes) to the CSV itself, as `experiment` does
    c.update({"analysis.experiment.training_min": args.training_min, "analysis.experiment.trials": args.trials,
              "analysis.experiment.trial_min": args.minutes, "analysis.experiment.workers": 1,
              "analysis.experiment.calibrate_min": args.calibrate_min, "analysis.experiment.calibrate_depth": "on",
              "analysis.experiment.ladder_swings": args.ladder_swings, "analysis.reestimate": False})
    doc = experiment(c, d, seed=args.seed, user_gait=str(csv), progress=False, say=lambda m: say(f"  {m}"))
    mj, re = doc.get("minjerk", {}), doc.get("reactive", {})
    sessions = load_sessions(sorted(d.glob("trial_*.mcap")))
    lad = doc.get("ladder") or {}
    row.update({
        "elicitation": {k: (doc.get("elicitation") or {}).get(k) for k in ("depth_mean_m", "baseline_trip_rate", "in_target")},
        "training": {k: doc["experiment"]["runs"]["training_walk"].get(k) for k in ("minutes", "clean_swings", "note")},
        "minjerk_trip_rate": mj.get("trip_rate"), "reactive_trip_rate": re.get("trip_rate"),
        "minjerk_swings": mj.get("swings"), "reactive_swings": re.get("swings"),
        "trip_reduction": doc.get("trip_reduction"),
        "ekf_rmse_mm": (doc.get("estimation") or {}).get("heel_toe_rmse_mm"),
        "landing_knee_deg": {"minjerk": (mj.get("landing_knee_deg") or {}).get("median"),
                             "reactive": (re.get("landing_knee_deg") or {}).get("median")},
        "peak_knee_deg": _peak_knees(sessions),
        "planner_statuses": (doc.get("planner") or {}).get("statuses"),
        "avoidable_trip_rate": doc.get("avoidable_trip_rate"),
        "reactive_avoided_of_avoidable": doc.get("reactive_avoided_of_avoidable"),
        "ladder": {"rungs": lad.get("rungs"), "largest_loss": lad.get("largest_loss"), "swings": lad.get("swings"),
                   "reactive_rungs": lad.get("reactive_rungs"), "reactive_largest_loss": lad.get("reactive_largest_loss")},
        "protocol_s": round(time.perf_counter() - t0, 1)})
    row["misses"] = misses(row)
    say(f"  trials: minjerk {row['minjerk_trip_rate']}, reactive {row['reactive_trip_rate']}, reduction "
        f"{row['trip_reduction']}, avoided of avoidable {row['reactive_avoided_of_avoidable']}, EKF "
        f"{row['ekf_rmse_mm']} mm ({row['protocol_s']} s)")
    return row


def misses(r: dict) -> list[str]:
    """The goals (issue 22) this gait misses."""
    out = []
    b = r["baseline"]
    if b["trip_rate"] > GOALS["baseline_trip_rate"]:
        out.append("baseline trips")
    lk = b.get("landing_knee_median_deg")
    if lk is None or not (GOALS["landing_knee_deg"][0] <= lk <= GOALS["landing_knee_deg"][1]):
        out.append("landing knee")
    if "trip_reduction" in r:
        if r["trip_reduction"] is None or r["trip_reduction"] < GOALS["trip_reduction"]:
            out.append("trip reduction")
        a = r.get("reactive_avoided_of_avoidable")
        if a is not None and a < GOALS["avoided_of_avoidable"]:
            out.append("avoided of avoidable")
        if r.get("ekf_rmse_mm") is None or r["ekf_rmse_mm"] > GOALS["ekf_rmse_mm"]:
            out.append("EKF")
        pk = r.get("peak_knee_deg") or {}
        if "minjerk" in pk and "reactive" in pk and abs(pk["reactive"] - pk["minjerk"]) > GOALS["peak_knee_vs_minjerk_deg"]:
            out.append("peak knee")
    return out


def _f(x, fmt="{:.1f}", scale=1.0):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x * scale)


def table(rows: list[dict]) -> str:
    head = ("| gait | held out | baseline trips, no elicitation (≤ 2%) | landing knee ° (2 ± 2) | clearance mm tuned / "
            "untuned | elicitation depth mm (baseline rate) | trips min-jerk → reactive | reduction (≥ 90%) | "
            "avoidable trip rate | avoided of avoidable (≥ 95%) | EKF mm (≤ 10) | peak knee ° mj / re (≤ 10 apart) "
            "| ladder: min-jerk ref / EKF+GP / truth+GP / oracle / best | largest loss (reactive swings: ran → plan → …) "
            "| misses |")
    lines = [head, "|" + "---|" * 15]
    for r in rows:
        b = r["baseline"]
        pk = r.get("peak_knee_deg") or {}
        el = r.get("elicitation") or {}
        lad = (r.get("ladder") or {}).get("rungs") or {}
        ll = (r.get("ladder") or {}).get("reactive_largest_loss") or (r.get("ladder") or {}).get("largest_loss") or {}
        rung = " / ".join(_f(lad.get(k), "{:.0f}%", 100) for k in
                          ("minjerk_reference", "ekf_gp", "truth_pose_gp", "oracle", "best_possible"))
        lines.append(
            f"| {r['gait']} | {'yes' if r.get('held_out') else ''} | {b['tripped_swings']}/{b['swings']} "
            f"({_f(b['trip_rate'], '{:.1f}%', 100)}) | {_f(b.get('landing_knee_median_deg'))} | "
            f"{_f((r.get('clearance_mm') or {}).get('tuned'), '{:.0f}')} / {_f((r.get('clearance_mm') or {}).get('untuned'), '{:.0f}')} | "
            f"{_f(el.get('depth_mean_m'), '{:.1f}', 1000)} ({_f(el.get('baseline_trip_rate'), '{:.0f}%', 100)}) | "
            f"{_f(r.get('minjerk_trip_rate'), '{:.0f}%', 100)} → {_f(r.get('reactive_trip_rate'), '{:.0f}%', 100)} | "
            f"{_f(r.get('trip_reduction'), '{:.0f}%', 100)} | {_f(r.get('avoidable_trip_rate'), '{:.0f}%', 100)} | "
            f"{_f(r.get('reactive_avoided_of_avoidable'), '{:.0f}%', 100)} | {_f(r.get('ekf_rmse_mm'))} | "
            f"{_f(pk.get('minjerk'), '{:.0f}')} / {_f(pk.get('reactive'), '{:.0f}')} | {rung} | {ll.get('between', '–')} | "
            f"{', '.join(r.get('misses') or misses(r)) or '–'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from services.acquisition import gait_family as gf

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaits", nargs="*", default=None, help="family members (default: all available)")
    ap.add_argument("--minutes", type=float, default=1.0, help="length of each trial")
    ap.add_argument("--training-min", type=float, default=1.0)
    ap.add_argument("--baseline-min", type=float, default=1.0)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--calibrate-min", type=float, default=0.5, help="rig minutes per depth tried by the calibration")
    ap.add_argument("--ladder-swings", type=int, default=40, help="elicited swings in the trip ladder")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", default="bench_users_out")
    ap.add_argument("--no-trials", action="store_true", help="only the fit and the baseline walk")
    ap.add_argument("--set", action="append", default=[], help="key=value for every run")
    ap.add_argument("--data", default=None, metavar="DIR",
                    help=f"the reference data folder (holding {gf.NONAN_FILE}) for the members derived from it")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    say = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    members = {m.name: m for m in gf.members()}
    names = args.gaits or list(members)
    rows = []
    for name in names:
        if name.endswith(".csv"):
            csv = Path(name)
            name = csv.stem
        else:
            d = gf.build(members[name], seed=args.seed, data_dir=args.data)
            if d is None:
                say(f"{name}: skipped (needs --data DIR with {gf.NONAN_FILE})")
                continue
            csv = gf.write_csv(d, out / f"{name}.csv")
        say(f"{name}:")
        mem = members.get(name)
        rows.append(run_gait(name, csv, out, args, say, held_out=bool(mem and mem.held_out)))
        (out / "users.json").write_text(json.dumps(rows, indent=1, default=str) + "\n")
    rows.sort(key=lambda r: bool(r.get("held_out")))     # the held-out members reported separately, last
    md = table(rows)
    (out / "users.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
