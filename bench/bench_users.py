"""The experiment protocol on every gait of the family (issue 14): does the system hold for users it was not tuned on?

    .venv/bin/python -m bench.bench_users [--gaits NAME ...] [--minutes 1] [--training-min 1] [--trials 1]
                                          [--baseline-min 1] [--seed 7] [--out DIR] [--no-trials] [--data DIR]

Per gait (:mod:`services.acquisition.gait_family`; members derived from the reference data are skipped unless
``--data DIR`` names that folder):

1. its CSV is written to ``DIR/<name>.csv`` and the rig fitted to it (:func:`services.acquisition.gait_fit.apply_fit`,
   as ``simulate`` and ``experiment`` do);
2. **baseline without elicitation**: the rig with the fitted minimum-jerk baseline for ``--baseline-min``
   minutes (:func:`services.acquisition.calibrate_trips.run_minjerk`): tripped swings, landing knee, peak knee;
3. the protocol of ``swingsafe experiment``, short: a minimum-jerk training walk (``--training-min``), the GP
   trained on it (tripped swings excluded), ``--trials`` trial(s) of ``--minutes`` with elicitation and the
   controller drawn per swing; the analysis of the trials (:func:`services.analysis.metrics.analyze`): trip
   rates and reduction, the EKF's heel/toe RMSE in swing (with the LIDAR), landing knee per controller, planner
   statuses; and the median peak swing knee flexion per controller, from truth.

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
         "peak_knee_vs_minjerk_deg": 10.0}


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


def run_gait(name: str, csv: Path, out: Path, args, say) -> dict:
    from services.acquisition.calibrate_trips import run_minjerk
    from services.acquisition.gait_fit import apply_fit
    from services.common.config import Config

    row: dict = {"gait": name}
    cfg = Config.load(None, args.set)
    cfg.update({"gait.user_gait_csv": str(csv), "rig.seed": args.seed})
    fit = apply_fit(cfg, csv, say=lambda m: say(f"  {m}"))
    row["fit"] = fit["fit"].summary()
    row["warnings"] = fit["warnings"]
    t0 = time.perf_counter()
    c = cfg.copy()
    c.update({"rig.controller": "minjerk", "trip.enabled": False})
    b = run_minjerk(c, args.baseline_min)
    row["baseline"] = b
    say(f"  baseline, no elicitation: {b['tripped_swings']}/{b['swings']} tripped, landing knee "
        f"{b['landing_knee_median_deg']:.1f}°, peak knee {b['peak_knee_median_deg']:.1f}° ({time.perf_counter() - t0:.0f} s)")
    if args.no_trials:
        return row
    from services.analysis import metrics
    from services.analysis.analyze_cmd import load_sessions
    from services.analysis.protocol import fit_gp as _train_gp, simulate_session as _simulate

    d = out / name
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    c = cfg.copy()
    c.update({"rig.controller": "minjerk", "trip.enabled": False})
    training = d / "training.mcap"
    row["training"] = {k: v for k, v in _simulate(c, args.training_min, training, False).items()
                       if k in ("swings", "tripped_swings", "trip_rate")}
    gp = _train_gp(c, [training], d / "gp_model.json")
    row["gp"] = {k: gp.get(k) for k in ("swings", "trip_swings", "samples")}
    trials = []
    for i in range(1, args.trials + 1):
        c = cfg.copy()
        c.update({"rig.controller": "ab", "trip.enabled": True, "rig.seed": args.seed * 1000 + i,
                  "gp.model_path": str(d / "gp_model.json"), "analysis.reestimate": False})
        p = d / f"trial_{i:02d}.mcap"
        _simulate(c, args.minutes, p, False)
        trials.append(p)
    sessions = load_sessions(trials)
    a = cfg.copy()
    a.update({"analysis.reestimate": False})
    doc = metrics.analyze(sessions, a)
    mj, re = doc.get("minjerk", {}), doc.get("reactive", {})
    row.update({
        "minjerk_trip_rate": mj.get("trip_rate"), "reactive_trip_rate": re.get("trip_rate"),
        "minjerk_swings": mj.get("swings"), "reactive_swings": re.get("swings"),
        "trip_reduction": doc.get("trip_reduction"),
        "ekf_rmse_mm": (doc.get("estimation") or {}).get("heel_toe_rmse_mm"),
        "landing_knee_deg": {"minjerk": (mj.get("landing_knee_deg") or {}).get("median"),
                             "reactive": (re.get("landing_knee_deg") or {}).get("median")},
        "peak_knee_deg": _peak_knees(sessions),
        "planner_statuses": (doc.get("planner") or {}).get("statuses"),
        "protocol_s": round(time.perf_counter() - t0, 1)})
    say(f"  trials: minjerk {row['minjerk_trip_rate']}, reactive {row['reactive_trip_rate']}, reduction "
        f"{row['trip_reduction']}, EKF {row['ekf_rmse_mm']} mm ({row['protocol_s']} s)")
    return row


def _f(x, fmt="{:.1f}", scale=1.0):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x * scale)


def table(rows: list[dict]) -> str:
    head = ("| gait | baseline trips (no elicitation) | trips minjerk → reactive (elicited) | reduction | EKF RMSE mm "
            "| landing knee ° mj / re | peak knee ° mj / re | planner statuses | fit |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        b = r["baseline"]
        pk = r.get("peak_knee_deg") or {}
        lk = r.get("landing_knee_deg") or {}
        lines.append(
            f"| {r['gait']} | {b['tripped_swings']}/{b['swings']} ({_f(b['trip_rate'], '{:.1f}%', 100)}) | "
            f"{_f(r.get('minjerk_trip_rate'), '{:.0f}%', 100)} → {_f(r.get('reactive_trip_rate'), '{:.0f}%', 100)} | "
            f"{_f(r.get('trip_reduction'), '{:.0f}%', 100)} | {_f(r.get('ekf_rmse_mm'))} | "
            f"{_f(lk.get('minjerk'))} / {_f(lk.get('reactive'))} | {_f(pk.get('minjerk'), '{:.0f}')} / "
            f"{_f(pk.get('reactive'), '{:.0f}')} | {json.dumps(r.get('planner_statuses') or {})} | {r['fit']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from services.acquisition import gait_family as gf

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gaits", nargs="*", default=None, help="family members (default: all available)")
    ap.add_argument("--minutes", type=float, default=1.0, help="length of each trial")
    ap.add_argument("--training-min", type=float, default=1.0)
    ap.add_argument("--baseline-min", type=float, default=1.0)
    ap.add_argument("--trials", type=int, default=1)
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
        rows.append(run_gait(name, csv, out, args, say))
        (out / "users.json").write_text(json.dumps(rows, indent=1, default=str) + "\n")
    md = table(rows)
    (out / "users.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
