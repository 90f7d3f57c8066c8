"""``swingsafe experiment [--user-gait CSV] [--seed N] [--out DIR] [--json] [--live]``: the paper's protocol.

The protocol itself is :func:`services.analysis.protocol.experiment` (batch, deterministic for a seed)
and :func:`services.analysis.live_experiment.live_experiment` (``--live``: in the live lab, in real time);
this module only parses the command line, routes the nodes' log records to ``DIR/experiment.log`` and
prints the summary.
"""
from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path

from services.analysis.protocol import experiment
from services.common.errors import UserError

HELP = "the paper's protocol end to end: training walk, GP, 10 trip-elicitation trials, analysis"


def add_arguments(p) -> None:
    p.add_argument("--user-gait", metavar="CSV", help="user-gait CSV to drive the simulated user")
    p.add_argument("--seed", type=int, default=0, help="seed of the whole protocol (default 0)")
    p.add_argument("--out", metavar="DIR", default="experiment", help="output directory (default ./experiment)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--live", action="store_true",
                   help="run the protocol in the live lab, in real time (services over Zenoh, the recorder service; "
                        "services/analysis/live_experiment.py)")
    p.add_argument("--minutes", type=float, default=3.0, help="with --live: trial minutes (default 3)")
    p.add_argument("--train-minutes", type=float, default=1.0,
                   help="with --live: minutes of the minimum-jerk training walk (default 1)")


@contextlib.contextmanager
def _service_log(path: Path):
    """The batch nodes' log records (state changes, fallbacks) go to DIR/experiment.log, not the terminal."""
    import logging

    lg = logging.getLogger("swingsafe")
    path.parent.mkdir(parents=True, exist_ok=True)
    h = logging.FileHandler(path, mode="w")
    h.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    old = (lg.level, lg.propagate)
    lg.addHandler(h)
    lg.setLevel(logging.INFO)
    lg.propagate = False
    try:
        yield
    finally:
        lg.removeHandler(h)
        h.close()
        lg.setLevel(old[0])
        lg.propagate = old[1]


def run(args, cfg) -> int:
    if args.user_gait and not Path(args.user_gait).exists():
        raise UserError(f"--user-gait {args.user_gait}: no such file")
    if args.live:
        from services.analysis.live_experiment import format_live, live_experiment

        doc = live_experiment(cfg, args.out, minutes=args.minutes, train_minutes=args.train_minutes, seed=args.seed,
                              user_gait=args.user_gait, progress=not args.no_progress)
        if args.json:
            json.dump(doc, sys.stdout, indent=2, default=str)
            sys.stdout.write("\n")
        else:
            from services.analysis.analyze_cmd import format_table

            print(format_table(doc))
            print(format_live(doc))
        return 0
    with _service_log(Path(args.out) / "experiment.log"):
        doc = experiment(cfg, args.out, seed=args.seed, user_gait=args.user_gait, progress=not args.no_progress)
    if args.json:
        json.dump(doc, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        from services.analysis.analyze_cmd import format_table

        print(format_table(doc))
        print()
        for r in doc["paper"]["comparison"]:
            print(f"{r['quantity']:<45} paper {r['paper']!s:>8}   swingsafe {r['swingsafe']!s:>8}")
    return 0
