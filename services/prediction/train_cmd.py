"""``swingsafe train-gp REC.mcap... --out MODEL``: fit the hip predictor on recorded swings."""
from __future__ import annotations

import json
import time
from pathlib import Path

from services.common import progress
from services.common.errors import UserError
from services.prediction import model_file
from services.prediction.dataset import SOURCES, load_swings, training_swings
from services.prediction.hip_predictor import HipPredictor

HELP = "train the swing-phase hip predictor on recorded swings"


def add_arguments(p) -> None:
    p.add_argument("recordings", nargs="+", metavar="REC.mcap", help="recordings with gait/events and a pose topic")
    p.add_argument("--out", required=True, metavar="MODEL", help="model file to write (JSON)")
    p.add_argument("--source", choices=SOURCES, default=None,
                   help="pose topic: estimate/leg, truth/leg, or auto (default: gp.pose_source)")
    p.add_argument("--json", action="store_true", help="print the fit summary as JSON")


def train(recordings, out, cfg, source: str | None = None) -> dict:
    """Fit the hip predictor on the swings of ``recordings`` (never tripped ones) and save it to ``out``;
    returns the fit's summary (what ``--json`` prints).  ``source``: the pose topic (default ``gp.pose_source``)."""
    out = Path(out)
    if not out.parent.exists():
        raise UserError(f"--out {out}: directory {out.parent} does not exist")
    source = source or cfg["gp.pose_source"]
    swings = [s for p in progress.each_file(recordings, "reading swings")
              for s in load_swings([p], source, cfg["gp.min_swing_samples"])]
    swings, n_tripped = training_swings(swings)      # never train on tripped swings (issue 14)
    if len(swings) < 2:
        raise UserError(f"{', '.join(map(str, recordings))}: found {len(swings)} complete swing(s) "
                        f"(toe_off → heel_strike/toe_strike with ≥ {cfg['gp.min_swing_samples']} pose samples); "
                        "need at least 2")
    t0 = time.perf_counter()
    try:
        with progress.working(f"fitting the GP on {len(swings)} swings"):
            pred = HipPredictor.fit([s.as_tuple() for s in swings], n_inducing=cfg["gp.n_inducing"],
                                    optimize_inducing=cfg["gp.optimize_inducing"],
                                    rate_hz=cfg["gp.condition_rate_hz"], seed=cfg["gp.seed"],
                                    maxiter=cfg["gp.maxiter"], max_opt_points=cfg["gp.max_opt_points"] or None)
    except ValueError as e:
        raise UserError(f"training failed: {e}") from None
    elapsed = time.perf_counter() - t0
    pred.info["train_s"] = round(elapsed, 3)
    pred.info["source"] = swings[0].source
    pred.info["trip_swings"] = sum(s.trip for s in swings)
    pred.info["excluded_trip_swings"] = n_tripped
    model_file.save(out, pred, recordings=[str(r) for r in recordings])
    return {"model": str(out), "swings": len(swings), "samples": pred.info["samples"],
            "source": swings[0].source, "trip_swings": pred.info["trip_swings"],
            "excluded_trip_swings": n_tripped, "train_s": round(elapsed, 2),
            "recordings": len(recordings), "thigh_angle": _summ(pred.thigh, "rad"),
            "hip_height": _summ(pred.height, "m")}


def run(args, cfg) -> int:
    summary = train(args.recordings, args.out, cfg, args.source)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"trained on {summary['swings']} swings ({summary['samples']} samples, {summary['source']}/leg, "
              f"{summary['trip_swings']} with trips) from {summary['recordings']} recording(s) "
              f"in {summary['train_s']:.1f} s -> {summary['model']}")
        for k in ("thigh_angle", "hip_height"):
            s = summary[k]
            print(f"  {k:<12} FITC lengthscale {s['lengthscale_s']:.3f} s, noise std {s['noise_std']:.4g}; "
                  f"RQ std {s['rq_std']:.4g}, lengthscale {s['rq_lengthscale_s']:.3f} s, alpha {s['rq_alpha']:.3g}, "
                  f"white std {s['white_std']:.3g} ({s['units']})")
    return 0


def _summ(om, units: str) -> dict:
    g, r = om.gp, om.rq
    return {"units": units,
            "lengthscale_s": g.hyper.lengthscale, "noise_std": (g.hyper.noise_variance ** 0.5) * g.scale,
            "rq_std": r.variance ** 0.5, "rq_lengthscale_s": r.lengthscale, "rq_alpha": r.alpha,
            "white_std": r.white_variance ** 0.5}
