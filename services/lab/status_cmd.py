"""``swingsafe status [--json]``: the lab running on this state folder, from another terminal.

From the state folder (``lab.json``, written by ``up`` under its lock): the lab's pid, router,
dashboard URL and children's pids; from the bus (for ``--listen-s``): each service's heartbeat
(state, rate, age, lateness, last error), the supervisor's restarts, the recorder's file.
Exit 0 when a lab runs, 3 when none does (as ``systemctl status``).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import msgspec

HELP = "show the running lab: services, pids, rates, heartbeat ages, the recorder's file, the dashboard URL"


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print the same as JSON")
    p.add_argument("--listen-s", type=float, default=1.5, help="how long to listen for heartbeats (default 1.5 s)")


def _bus(cfg, info: dict):
    import zenoh

    from services.common.bus import Bus, zenoh_config

    c = cfg.copy()
    c.update(info.get("bus") or {})
    conf = zenoh_config(c["bus.mode"], c["bus.connect"], "", c["bus.config_file"])
    conf.insert_json5("connect/timeout_ms", "3000")     # a lab whose router is down: say so, do not hang
    conf.insert_json5("connect/exit_on_failure", "true")
    return Bus(zenoh.open(conf), (info.get("rigs") or [c["bus.rig"]])[0], "status")


def _listen(cfg, info: dict, listen_s: float) -> tuple[dict, dict, str]:
    """(heartbeats by child name, the recorder's state, error) from the bus."""
    beats: dict[str, dict] = {}
    rec: dict = {}
    first = (info.get("rigs") or ["sim0"])[0]

    def on_status(key: str, payload: bytes) -> None:
        try:
            d = msgspec.json.decode(payload)
        except msgspec.DecodeError:
            return
        rig, name = key.split("/")[1], key.rsplit("/", 1)[1]
        beats[name if rig == first else f"{name}@{rig}"] = d

    def on_rec(key: str, payload: bytes) -> None:
        try:
            rec.update(msgspec.json.decode(payload))
        except msgspec.DecodeError:
            pass

    try:
        with _bus(cfg, info) as bus:
            bus.subscribe_raw("swingsafe/*/status/*", on_status)
            bus.subscribe_raw("swingsafe/*/recorder/state", on_rec)
            deadline = time.monotonic() + listen_s
            while time.monotonic() < deadline:
                bus.poll(0.1)
    except Exception as e:  # noqa: BLE001 - the state folder's part is still worth showing
        return beats, rec, f"bus: {type(e).__name__}: {e}"[:200]
    return beats, rec, ""


def snapshot(cfg, listen_s: float = 1.5) -> dict:
    """What ``status --json`` prints."""
    from services.lab import state

    folder = Path(cfg["lab.state_dir"]).resolve()
    if not state.held(folder):
        return {"running": False, "state_dir": str(folder)}
    info = state.read_info(folder)
    beats, rec, err = _listen(cfg, info, listen_s)
    now = time.time()
    lab = beats.pop("lab", {})
    lc = lab.get("counters") or {}
    services = {}
    for name in sorted(set(info.get("children") or {}) | set(beats)):
        b = beats.get(name, {})
        services[name] = {
            "pid": (info.get("children") or {}).get(name) or b.get("pid") or 0,
            "alive": bool(lc.get(f"alive.{name}", 1.0 if name in (info.get("children") or {}) else 0.0)),
            "restarts": int(lc.get(f"restarts.{name}", 0)),
            "state": b.get("state", ""), "rate_hz": b.get("rate_hz"),
            "heartbeat_age_s": round(now - b["wall_time"], 2) if "wall_time" in b else None,
            "lateness_ms": b.get("lateness_ms"), "last_error": b.get("last_error", "")}
    return {"running": True, "state_dir": str(folder), "pid": info.get("pid"), "url": info.get("url", ""),
            "dashboard": bool(info.get("dashboard")),
            "endpoint": info.get("endpoint", ""), "security": info.get("security", ""),
            "uptime_s": round(now - info.get("started_wall", now), 1), "lab_state": lab.get("state", ""),
            "last_error": lab.get("last_error", ""), "services": services,
            "recorder": {k: rec.get(k) for k in ("recording", "path", "messages", "bytes", "error")} if rec else {},
            "bus_error": err}


def _text(s: dict) -> str:
    if not s["running"]:
        return f"no lab running on {s['state_dir']}"
    out = [f"SwingSafe lab: pid {s['pid']}, up {s['uptime_s']:.0f} s, {s['lab_state'] or 'no heartbeat'}, "
           f"state {s['state_dir']}",
           f"  dashboard: {s['url'] or ('(not ready yet)' if s['dashboard'] else '(not started)')}", f"  router: {s['endpoint']} (security: {s['security']})"]
    r = s["recorder"]
    if r:
        out.append(f"  recorder: {'recording to' if r.get('recording') else 'idle, last file'} {r.get('path') or '-'}"
                   f" ({r.get('messages') or 0} messages, {(r.get('bytes') or 0) / 1e6:.1f} MB)"
                   + (f"  error: {r['error']}" if r.get("error") else ""))
    if s["last_error"]:
        out.append(f"  last crash: {s['last_error']}")
    if s["bus_error"]:
        out.append(f"  {s['bus_error']}")
    out.append(f"  {'service':16s} {'pid':>7s} {'state':9s} {'rate Hz':>8s} {'heartbeat':>10s} {'restarts':>8s}")
    for n, v in s["services"].items():
        rate = f"{v['rate_hz']:.1f}" if v["rate_hz"] is not None else "-"
        age = f"{v['heartbeat_age_s']:.1f} s" if v["heartbeat_age_s"] is not None else "-"
        st = v["state"] or ("up" if v["alive"] else "down")
        out.append(f"  {n:16s} {v['pid']:>7d} {st:9s} {rate:>8s} {age:>10s} {v['restarts']:>8d}"
                   + (f"  {v['last_error'][:60]}" if v["last_error"] else ""))
    return "\n".join(out)


def run(args, cfg) -> int:
    s = snapshot(cfg, args.listen_s)
    print(json.dumps(s, indent=2) if args.json else _text(s), flush=True)
    return 0 if s["running"] else 3
