"""A rig-side observer of a live lab, in-process or as a subprocess (inside a network namespace).

It watches heartbeats (``status/*``), plans (``plan/trajectory``), poses (``estimate/batch``: the
newest pose of each batch) and the measured joints (every frame of ``sensors/batch``, checked for
NaN and range).

``python -m tests.lab.observer --zenoh-config F [--connect E] [--seconds S] [--topics st,plan,j]``
prints one JSON object per line: ``{"k": "st"|"plan"|"est"|"j", ...}`` with the observer's wall time
``w`` (when it saw it) and, for heartbeats and plans, ``pub``: when the sample was published (the
publisher's clock, zenoh timestamping), which a slow observer cannot delay.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time

import msgspec

KNEE = (-10.0, 130.0)      # wider than every configurable joint range: a value outside is a fault
ANKLE = (-50.0, 40.0)


def _pub(smp) -> float | None:
    """Wall time at which the sample was published (s), from its zenoh timestamp."""
    ts = smp.timestamp
    return ts.get_time_as_ntp64().as_nanos() / 1e9 if ts is not None else None


class Observer:
    def __init__(self, emit=None):
        self.lock = threading.Lock()
        self.status: dict[str, dict] = {}
        self.status_n: dict[str, int] = {}
        self.plans: list[dict] = []
        self.est_t: list[tuple[float, float]] = []      # (rig t, wall)
        self.joints_n = 0
        self.joints_bad: list[dict] = []
        self.emit = emit
        self._subs = []

    def attach(self, session, rig: str = "sim0", topics=("st", "plan", "est", "j")) -> None:
        p = f"swingsafe/{rig}/"
        subs = {"st": ("status/*", self._on_status), "plan": ("plan/trajectory", self._on_plan),
                "est": ("estimate/batch", self._on_est), "j": ("sensors/batch", self._on_joints)}
        self._subs = [session.declare_subscriber(p + subs[k][0], subs[k][1]) for k in topics]

    def detach(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs = []

    def _out(self, d: dict) -> None:
        if self.emit is not None:
            self.emit(d)

    def _on_status(self, smp) -> None:
        try:
            d = msgspec.json.decode(smp.payload.to_bytes())
        except msgspec.DecodeError:
            return
        if not isinstance(d, dict) or not isinstance(d.get("service"), str):
            return
        e = {"k": "st", "s": d["service"], "state": d.get("state"), "why": d.get("last_error", ""),
             "c": d.get("counters", {}), "pid": d.get("pid"), "t": d.get("t"), "w": time.time(), "pub": _pub(smp)}
        with self.lock:
            self.status[d["service"]] = e
            self.status_n[d["service"]] = self.status_n.get(d["service"], 0) + 1
        self._out(e)

    def _on_plan(self, smp) -> None:
        w = time.time()
        try:
            d = msgspec.json.decode(smp.payload.to_bytes())
        except msgspec.DecodeError:
            return
        if not (isinstance(d, dict) and isinstance(d.get("t"), float) and isinstance(d.get("status"), str)
                and isinstance(d.get("swing"), int)):
            return                      # not a plan (a fuzz test may be feeding the topic)
        finite = all(math.isfinite(c) for j in ("knee", "ankle") for row in d.get(j, {}).get("coeffs", [])
                     for c in row if isinstance(c, (int, float)))
        e = {"k": "plan", "t": d.get("t"), "swing": d.get("swing"), "ctl": d.get("controller"),
             "status": d.get("status"), "sensor_t": d.get("sensor_t"), "finite": finite, "w": w, "pub": _pub(smp)}
        with self.lock:
            self.plans.append(e)
        self._out(e)

    def _on_est(self, smp) -> None:
        w = time.time()
        try:
            t = msgspec.json.decode(smp.payload.to_bytes()).get("t")      # the batch's newest pose
        except (msgspec.DecodeError, AttributeError):
            return
        if not isinstance(t, float) or not math.isfinite(t):
            return
        with self.lock:
            self.est_t.append((t, w))
            if len(self.est_t) > 200_000:
                del self.est_t[:100_000]
        if self.emit is not None:
            self._out({"k": "est", "t": t, "w": w})

    def _on_joints(self, smp) -> None:
        try:
            d = msgspec.json.decode(smp.payload.to_bytes())
        except msgspec.DecodeError:
            return
        frames = d.get("frames") if isinstance(d, dict) else None
        if not isinstance(frames, list):
            return                      # not a sensor batch (fuzzing)
        for f in frames:
            if not (isinstance(f, dict) and isinstance(f.get("t"), float) and {"knee_deg", "ankle_deg"} <= set(f)):
                return
            k, a = f.get("knee_deg"), f.get("ankle_deg")
            ok = (isinstance(k, (int, float)) and isinstance(a, (int, float)) and math.isfinite(k) and math.isfinite(a)
                  and KNEE[0] <= k <= KNEE[1] and ANKLE[0] <= a <= ANKLE[1])
            with self.lock:
                self.joints_n += 1
                if not ok:
                    self.joints_bad.append({"t": f.get("t"), "knee": k, "ankle": a})
            if not ok:
                self._out({"k": "jbad", "t": f.get("t"), "knee": k, "ankle": a, "w": time.time()})
            elif self.emit is not None and self.joints_n % 500 == 0:
                self._out({"k": "j", "n": self.joints_n, "bad": len(self.joints_bad), "t": f.get("t"),
                           "w": time.time()})


def main(argv: list[str] | None = None) -> int:
    import zenoh

    ap = argparse.ArgumentParser()
    ap.add_argument("--zenoh-config", default="")
    ap.add_argument("--connect", default="")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--topics", default="st,plan,est,j", help="of st, plan, est, j")
    a = ap.parse_args(argv)
    conf = zenoh.Config.from_file(a.zenoh_config) if a.zenoh_config else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    if a.connect:
        conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    out_lock = threading.Lock()

    def emit(d):
        with out_lock:
            sys.stdout.write(json.dumps(d) + "\n")
            sys.stdout.flush()

    s = zenoh.open(conf)
    obs = Observer(emit)
    try:
        obs.attach(s, topics=[t for t in a.topics.split(",") if t])
        emit({"k": "ready", "w": time.time()})
        t_end = time.monotonic() + a.seconds
        while time.monotonic() < t_end:
            time.sleep(0.1)
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        obs.detach()
        s.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
