"""``swingsafe replay REC.mcap [--speed X] [--loop] [--rig R]``: publish a recording onto the bus with its
original timing (the dashboard shows a past session as if live).

``swingsafe replay REC.mcap --rerun estimation,prediction,planning --out NEW.mcap [--set key=value]``
instead re-runs those stages offline on the recording's inputs (no bus) and writes NEW.mcap for A/B
analysis (``swingsafe analyze OLD.mcap`` against ``NEW.mcap``).
"""
from __future__ import annotations

import json
import signal
import sys
import threading
from pathlib import Path

from services.common.errors import UserError

HELP = "publish a recording onto the bus with its original timing (or --rerun stages offline for A/B)"


def add_arguments(p) -> None:
    p.add_argument("recording", metavar="REC.mcap")
    p.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    p.add_argument("--loop", action="store_true", help="start over at the end, until Ctrl-C")
    p.add_argument("--rig", help="publish under this rig instead of the recorded one")
    p.add_argument("--all-topics", action="store_true", help="also replay status/, params/ and recorder/ topics")
    p.add_argument("--connect", help="zenoh endpoint(s) of the router (sets bus.mode=client and bus.connect)")
    p.add_argument("--rerun", metavar="SERVICES", help="offline: re-run these stages (comma-separated) on the "
                   "recording's inputs instead of publishing")
    p.add_argument("--out", metavar="FILE", help="with --rerun: the new recording")


def run(args, cfg) -> int:
    from services.common import mcap_io
    from services.recorder import replay as rp

    src = Path(args.recording)
    if not src.exists():
        raise UserError(f"{src}: no such recording")
    if args.speed <= 0:
        raise UserError(f"--speed {args.speed}: must be positive")
    if args.rerun:
        if not args.out:
            raise UserError("--rerun needs --out FILE")
        from services.common import progress

        # no total: the recording's message count is not the count of samples once batches expand
        with progress.bar(desc="re-running", unit="msg") as b:
            res = rp.rerun([src], [s.strip() for s in args.rerun.split(",") if s.strip()], cfg, args.out,
                           progress=lambda n: b.update(n - b.n))
        print(json.dumps(res, indent=2))
        return 0
    from services.common.bus import Bus, Publisher

    if args.connect:
        cfg.set("bus.mode", "client")
        cfg.set("bus.connect", args.connect)
    # validate the file before opening the bus
    next(iter(mcap_io.read_messages(src, decode=False)), None)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with Bus.from_config(cfg, "replay") as bus:
        pubs: dict[str, Publisher] = {}

        def publish(key: str, payload: bytes) -> None:
            p = pubs.get(key)
            if p is None:
                p = pubs[key] = Publisher(bus, key, True)
            p.put_raw(payload)

        st = rp.replay(lambda: rp.replay_items(src, rig=args.rig, all_topics=args.all_topics), publish,
                       speed=args.speed, loop=args.loop, stop=stop)
    print(json.dumps(st.summary()), file=sys.stderr)
    return 0
