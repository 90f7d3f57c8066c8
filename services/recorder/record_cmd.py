"""``swingsafe record [--out FILE] [--rig R | --all-rigs] [--session NAME] [--notes TEXT]``: live topics to MCAP.

Runs the recorder service in this process until SIGINT/SIGTERM, which finalise the file.
"""
from __future__ import annotations

import sys

HELP = "record the live topics of one rig (or all rigs) to MCAP until Ctrl-C / SIGTERM"


def add_arguments(p) -> None:
    p.add_argument("--out", metavar="FILE", help="recording file (default: a new file in recorder.dir)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rig", help="rig to record (sets bus.rig)")
    g.add_argument("--all-rigs", action="store_true", help="record every rig (swingsafe/*/**)")
    p.add_argument("--session", default="", help="session name (metadata, and the default file name)")
    p.add_argument("--notes", default="", help="notes stored in the session metadata")
    p.add_argument("--connect", help="zenoh endpoint(s) of the router (sets bus.mode=client and bus.connect)")
    p.add_argument("--max-loss", type=float, metavar="S", help="crash loss bound, s (sets recorder.max_loss_s)")


def run(args, cfg) -> int:
    import logging

    from services.common.runtime import run_live
    from services.recorder.node import RecorderNode

    logging.basicConfig(level=logging.INFO, format="%(asctime)s record %(levelname)s %(message)s")
    if args.rig:
        cfg.set("bus.rig", args.rig)
    if args.connect:
        cfg.set("bus.mode", "client")
        cfg.set("bus.connect", args.connect)
    if args.max_loss is not None:
        cfg.set("recorder.max_loss_s", args.max_loss)
    cfg.set("recorder.all_rigs", bool(args.all_rigs))
    cfg.set("recorder.autostart", True)
    if args.out:
        cfg.set("recorder.out", args.out)
    cfg.set("recorder.session", args.session)
    cfg.set("recorder.notes", args.notes)
    rc = run_live(RecorderNode, cfg)
    out = cfg["recorder.out"]
    if out:
        from pathlib import Path

        from services.recorder.check import lossless_report

        if Path(out).exists():
            rep = lossless_report(out)
            lost = sum(v["lost"] or 0 for v in rep.values())
            print(f"recording finished: {out}; against the publishers' counters: "
                  + ("nothing lost" if not lost else f"{lost} messages missing"), file=sys.stderr)
            for name, v in rep.items():
                if v["published"] is not None:
                    print(f"  {name}: published {v['published']}, recorded {v['recorded']}", file=sys.stderr)
    return rc
