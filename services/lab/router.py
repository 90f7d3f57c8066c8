"""The embedded Zenoh router as a process: ``python -m services.lab.router [--config F] [--listen E,...]``.

A zenoh-python session in router mode (``services.common.bus.open_router``), from a
zenoh JSON5 configuration (e.g. a rendered ``deploy/zenoh-lab-router.json5``) with
``--listen`` replacing its listen endpoints.  Prints ``ready`` once listening, runs
until SIGINT/SIGTERM, then closes the session.  ``swingsafe up`` supervises it like
any service.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading


def open_lab_router(config_file: str = "", listen: str = ""):
    import zenoh

    eps = [e.strip() for e in listen.split(",") if e.strip()]
    if config_file:
        conf = zenoh.Config.from_file(config_file)
        if eps:
            conf.insert_json5("listen/endpoints", json.dumps(eps))
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(conf)
    from services.common.bus import open_router

    return open_router(eps or ["tcp/127.0.0.1:7447"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.lab.router")
    ap.add_argument("--config", default="", help="zenoh JSON5 configuration (router)")
    ap.add_argument("--listen", default="", help="comma-separated listen endpoints (replace the file's)")
    a = ap.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        session = open_lab_router(a.config, a.listen)
    except Exception as e:  # noqa: BLE001 - report a bad config in one line
        print(f"router: cannot start: {e}", file=sys.stderr, flush=True)
        return 2
    try:
        print("ready", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
