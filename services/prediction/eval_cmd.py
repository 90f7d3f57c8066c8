"""``swingsafe eval-gp --model MODEL REC.mcap... [--json]``: forecast RMSE at 50/100/200 ms.

Conditioned (eq. 26 on the last ≤ 10 samples at 100 Hz) against the plain GP
mean and against holding the last value; see :mod:`services.prediction.evaluate`.
Swings with a trip in ``truth/trips`` are also reported on their own.
"""
from __future__ import annotations

import json
import math

from services.common import progress
from services.common.errors import UserError
from services.prediction import model_file
from services.prediction.dataset import SOURCES, load_swings
from services.prediction.evaluate import evaluate, format_table

HELP = "forecast accuracy of a GP model on recordings (RMSE at 50/100/200 ms)"


def _horizons(text: str) -> list[float]:
    try:
        hs = [float(x) / 1e3 for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--horizons-ms {text!r}: expected comma-separated milliseconds, e.g. 50,100,200") from None
    if not hs or any(not (0 < h <= 1.0) for h in hs):
        raise UserError(f"--horizons-ms {text!r}: each horizon must be in (0, 1000] ms")
    return hs


def add_arguments(p) -> None:
    p.add_argument("--model", required=True, metavar="MODEL", help="model file from train-gp")
    p.add_argument("recordings", nargs="+", metavar="REC.mcap")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--source", choices=SOURCES, default=None, help="pose topic (default: gp.pose_source)")
    p.add_argument("--horizons-ms", default="50,100,200", help="forecast horizons, ms (default 50,100,200)")


def run(args, cfg) -> int:
    horizons = _horizons(args.horizons_ms)
    # the service's measurement-noise floor, so the figures are what the service would forecast
    pred = model_file.load(args.model).with_white_floor(math.radians(cfg["gp.min_white_std_deg"]),
                                                        cfg["gp.min_white_std_mm"] / 1e3)
    swings = [s for p in progress.each_file(args.recordings, "reading swings")
              for s in load_swings([p], args.source or cfg["gp.pose_source"], cfg["gp.min_swing_samples"])]
    if not swings:
        raise UserError(f"{', '.join(map(str, args.recordings))}: no complete swings with pose samples")
    flags = [s.trip for s in swings]
    with progress.working(f"forecasting {len(swings)} swings"):
        rep = evaluate(pred, [s.as_tuple() for s in swings], horizons, cfg["gp.condition_rate_hz"],
                       cfg["gp.max_conditioning"], trip_flags=flags if any(flags) else None)
    rep = {"model": str(args.model), "recordings": [str(r) for r in args.recordings], "swings": len(swings),
           "trip_swings": int(sum(flags)), "source": swings[0].source, **rep}
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(f"{args.model}: {len(swings)} swings ({rep['trip_swings']} with trips, {rep['source']}/leg), "
              f"{rep['forecasts']} forecasts; RMSE (thigh deg, hip height mm)")
        print(format_table(rep))
    return 0
