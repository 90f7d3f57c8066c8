"""Health check of one service: ``python -m services.lab.health NAME [--rig R] [--zenoh-config F] [--connect E]``.

Exit 0 when a heartbeat ``status/NAME`` of that service (state not ``error``) arrives
within ``--timeout`` seconds, else 1.  The containers of docker-compose.yml use it
with their own zenoh client configuration (every authenticated user may subscribe).
"""
from __future__ import annotations

import argparse
import json
import sys
import threading

import msgspec

from schemas import topics


def wait_heartbeat(name: str, rig: str = topics.DEFAULT_RIG, zenoh_config: str = "", connect: str = "",
                   timeout_s: float = 3.0) -> dict | None:
    import zenoh

    conf = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps([e for e in connect.split(",") if e]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    conf.insert_json5("connect/exit_on_failure", "true")
    got: list[dict] = []
    ev = threading.Event()

    def on(sample) -> None:
        # lenient on purpose: a heartbeat is a heartbeat even if one field is off (t is null before any input)
        try:
            st = msgspec.json.decode(sample.payload.to_bytes())
        except msgspec.DecodeError:
            return
        if isinstance(st, dict) and st.get("service") == name and st.get("state") != "error":
            got.append(st)
            ev.set()

    try:
        session = zenoh.open(conf)
    except Exception:  # noqa: BLE001 - no router: unhealthy
        return None
    try:
        sub = session.declare_subscriber(topics.status_key(rig, name), on)
        ev.wait(timeout_s)
        sub.undeclare()
    finally:
        session.close()
    return got[0] if got else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.lab.health")
    ap.add_argument("name")
    ap.add_argument("--rig", default=topics.DEFAULT_RIG)
    ap.add_argument("--zenoh-config", default="")
    ap.add_argument("--connect", default="")
    ap.add_argument("--timeout", type=float, default=3.0)
    a = ap.parse_args(argv)
    st = wait_heartbeat(a.name, a.rig, a.zenoh_config, a.connect, a.timeout)
    if st is None:
        print(f"{a.name}: no heartbeat within {a.timeout:g} s", file=sys.stderr)
        return 1
    print(f"{a.name}: {st.get('state')} rate {st.get('rate_hz')} Hz drops {st.get('drops')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
