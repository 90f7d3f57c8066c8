"""What one message costs on the bus (issue 13): encode, decode, put, route, deliver.

Every 1 kHz topic costs each process on its path a fixed amount per message, whatever it
carries.  This stage measures those amounts so that the live layout (``schemas/topics.py``)
can be chosen from figures:

* ``encode_us`` / ``decode_us``: msgspec JSON of each live message type, in this process
  (median of 2000; p99 beside it);
* over a real router (``services.lab.router`` in a child process) with one publisher process
  and ``subscribers`` typed subscriber processes (``Bus.subscribe`` + ``Bus.poll``, as a
  service runs), side by side: one frame per message at 1 kHz (what a tick-per-message
  layout costs) and 10 frames per message at 100 Hz (``sensors/batch``, the live layout),
  for ``seconds`` each: ``put_cpu_us`` (publisher CPU per message, encode and its 1 kHz /
  100 Hz pacing loop included), ``deliver_cpu_us`` (each subscriber's CPU per message:
  zenoh's thread, the hand-off to the service's thread, dispatch and decode) and
  ``route_cpu_us`` (router CPU per message per subscriber), each the process CPU time over
  the message count, from ``/proc``; and ``cpu_percent_at_rate``: what that stream costs each
  process, in % of one core.  ``idle`` sends nothing: the floor of a session and its loop.

``python -m bench.bench_bus [--seconds S]`` runs it alone.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _sample_messages() -> dict:
    from schemas import messages as m

    z3 = [0.0, 0.0, 0.0]
    frame = m.SensorFrame(t=12.345, gyro=[0.1, -2.3, 0.01], accel=[1.2, 0.3, 9.7], range_m=0.8123, lidar_valid=True,
                          knee_deg=45.2, knee_vel_dps=210.5, ankle_deg=-5.1, ankle_vel_dps=30.2, force_n=[1.0, 2.0, 640.0])
    est = m.EstimateLeg(t=12.345, q=[0.99, 0.01, -0.12, 0.0], p=[0.1, 0.0, 0.5], v=[1.1, 0.0, -0.2], hip=[0.3, 0, 0.9],
                        knee=[0.4, 0, 0.5], ankle=[0.5, 0, 0.1], heel=[0.45, 0, 0.05], toe=[0.7, 0, 0.03],
                        thigh_angle_deg=20.0, hip_height_m=0.9, cov_diag=[1e-4] * 10, knee_deg=45.2, ankle_deg=-5.1)
    truth = m.TruthLeg(t=12.345, phase="swing", swing=3, controller="reactive", hip=z3, knee=z3, ankle=z3, heel=z3,
                       toe=z3, thigh_angle_deg=20.0, hip_height_m=0.9, knee_deg=45.0, ankle_deg=-5.0, grf_n=z3)
    return {"sensors/frame": frame, "estimate/leg": est, "truth/leg": truth,
            "estimate/batch": m.EstimateBatch(t=12.345, samples=[est] * 10),
            "sensors/batch": m.SensorBatch(t=12.345, frames=[frame] * 10),
            "truth/batch": m.TruthBatch(t=12.345, samples=[truth] * 10)}


def codec_costs(n: int = 2000) -> dict:
    from services.common.bus import encode

    out = {}
    for name, msg in _sample_messages().items():
        dec = msgspec.json.Decoder(type(msg))
        payload = encode(msg)
        enc_t, dec_t = [], []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            encode(msg)
            t1 = time.perf_counter_ns()
            dec.decode(payload)
            t2 = time.perf_counter_ns()
            enc_t.append(t1 - t0)
            dec_t.append(t2 - t1)
        out[name] = {"bytes": len(payload), "encode_us_p50": round(np.median(enc_t) / 1e3, 2),
                     "encode_us_p99": round(np.percentile(enc_t, 99) / 1e3, 2),
                     "decode_us_p50": round(np.median(dec_t) / 1e3, 2),
                     "decode_us_p99": round(np.percentile(dec_t, 99) / 1e3, 2)}
    return out


def _cpu_s(pid: int) -> float:
    from services.lab.supervisor import cpu_seconds

    return cpu_seconds(pid) or 0.0


# ---------------------------------------------------------------- child roles
def _session(endpoint: str):
    import zenoh

    from services.common.bus import Bus, zenoh_config

    conf = zenoh_config("client", connect=endpoint)
    conf.insert_json5("connect/timeout_ms", "20000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return Bus(zenoh.open(conf))


# rate, sample message; "idle": nothing sent (what a zenoh session and a service loop cost at rest)
KINDS = {"idle": (0.0, "sensors/frame"), "frame": (1000.0, "sensors/frame"), "batch": (100.0, "sensors/batch")}


def _payload_type(kind: str):
    return type(_sample_messages()[KINDS[kind][1]])


def pub_main(endpoint: str, seconds: float, kind: str) -> int:
    """Publish ``bench/{kind}`` at its rate for ``seconds`` after ``go`` on stdin; print the count."""
    rate_hz, sample = KINDS[kind]
    msg = _sample_messages()[sample]
    with _session(endpoint) as bus:
        pub = bus.publisher(f"bench/{kind}")
        print("ready", flush=True)
        sys.stdin.readline()
        if not rate_hz:
            time.sleep(seconds + 0.5)
            print(0, flush=True)
            return 0
        period = 1.0 / rate_hz
        n = 0
        t_next = time.monotonic()
        t_end = t_next + seconds
        while t_next < t_end:
            msg.t = n * period
            pub.put(msg)
            n += 1
            t_next += period
            d = t_next - time.monotonic()
            if d > 0:
                time.sleep(d)
        time.sleep(0.5)          # let the last messages through before the session closes
        print(n, flush=True)
    return 0


def sub_main(endpoint: str, kind: str) -> int:
    """A typed subscriber run like a service: ``Bus.subscribe`` + ``Bus.poll``; prints its count at ``stop``."""
    import threading

    with _session(endpoint) as bus:
        n = [0]

        def on(_m):
            n[0] += 1
        bus.subscribe(f"bench/{kind}", on, msg_type=_payload_type(kind))
        stop = threading.Event()
        threading.Thread(target=lambda: (sys.stdin.readline(), stop.set(), bus.wake()), daemon=True).start()
        print("ready", flush=True)
        while not stop.is_set():
            bus.poll(0.25)
        print(n[0], flush=True)
    return 0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure_transport(kind: str, seconds: float = 10.0, subscribers: int = 1) -> dict:
    rate_hz = KINDS[kind][0]
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    kw = dict(cwd=str(ROOT), env=env, text=True, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    procs = []
    try:
        router = subprocess.Popen([sys.executable, "-m", "services.lab.router", "--listen", endpoint], **kw)
        procs.append(router)
        if "ready" not in router.stdout.readline():
            raise RuntimeError("the router did not start")
        subs = [subprocess.Popen([sys.executable, "-m", "bench.bench_bus", "--sub", endpoint, kind], **kw)
                for _ in range(subscribers)]
        procs += subs
        pub = subprocess.Popen([sys.executable, "-m", "bench.bench_bus", "--pub", endpoint, str(seconds), kind], **kw)
        procs.append(pub)
        for p in subs + [pub]:
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError("a bench_bus child did not start")
        time.sleep(1.0)
        c0 = {p.pid: _cpu_s(p.pid) for p in [router, pub, *subs]}
        pub.stdin.write("go\n")
        pub.stdin.flush()
        sent = int(pub.stdout.readline())
        c_pub = _cpu_s(pub.pid) - c0[pub.pid]
        c_router = _cpu_s(router.pid) - c0[router.pid]
        got, c_sub = [], []
        for p in subs:
            c_sub.append(_cpu_s(p.pid) - c0[p.pid])
            p.stdin.write("stop\n")
            p.stdin.flush()
            got.append(int(p.stdout.readline()))
        pub.wait(10)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
    return {"kind": kind, "rate_hz": rate_hz, "seconds": seconds, "subscribers": subscribers, "sent": sent, "received": got,
            "put_cpu_us": round(1e6 * c_pub / sent, 1) if sent else None,
            "deliver_cpu_us": [round(1e6 * c / g, 1) if g else None for c, g in zip(c_sub, got)],
            "route_cpu_us_per_subscriber": round(1e6 * c_router / sum(got), 1) if sum(got) else None,
            "cpu_percent_at_rate": {"publisher": round(100 * c_pub / seconds, 1),
                                    "router": round(100 * c_router / seconds, 1),
                                    "subscribers": [round(100 * c / seconds, 1) for c in c_sub]}}


def run(quick: bool) -> dict:
    load0 = os.getloadavg()
    out = {"codec": codec_costs(500 if quick else 2000)}
    secs = 3.0 if quick else 10.0
    for kind in KINDS:
        for n in ((1,) if kind == "idle" else (1, 2)):
            out[f"transport_{kind}_{n}_subscriber{'s' if n > 1 else ''}"] = measure_transport(kind, secs, n)
    out["loadavg_before"] = [round(x, 2) for x in load0]
    out["loadavg_after"] = [round(x, 2) for x in os.getloadavg()]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_bus")
    ap.add_argument("--pub", nargs=3, metavar=("ENDPOINT", "SECONDS", "KIND"))
    ap.add_argument("--sub", nargs=2, metavar=("ENDPOINT", "KIND"))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    if a.pub:
        return pub_main(a.pub[0], float(a.pub[1]), a.pub[2])
    if a.sub:
        return sub_main(*a.sub)
    print(json.dumps(run(a.quick), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
