"""Pipeline latency in the live lab (issue 9): rig sample → estimation → prediction → planning → rig.

Starts ``swingsafe up`` with the control services (acquisition, estimation, prediction,
planning; no dashboard, no recorder) on a private router port and watches the bus from
one client session, which stands where the rig is (one router hop, like acquisition).
Every message carries the rig time of the newest sensor sample behind it (``sensor_t``);
the latency of a stage is the wall time at which the observer receives the first message
of that stage with ``sensor_t = s`` minus the wall time at which it received the sensor
sample ``t = s``.  The plan's latency is the whole loop: sample → plan back at the rig.

Planner deadline misses at 100 Hz: plans whose own cycle time ``solve_ms`` exceeds the
10 ms period, and gaps of more than 15 ms between consecutive plans within one swing.
``quick``: 20 s of walking; otherwise 10 minutes (the issue's figure).
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

SERVICES = "acquisition,estimation,prediction,planning"
PERIOD_MS = 10.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs, q) -> float:
    return round(float(np.percentile(xs, q)), 3) if len(xs) else float("nan")


class Observer:
    """Wall arrival times (ns) of the sample keys of each stage, recorded in zenoh's threads."""

    def __init__(self):
        self.sensor: dict[float, int] = {}
        self.first: dict[str, dict[float, int]] = {"estimate": {}, "predict": {}, "plan": {}}
        self.plans: list[tuple[int, int, float, float, str]] = []   # (wall ns, swing, swing_time, solve_ms, status)
        self.status: dict[str, dict] = {}
        self.lock = threading.Lock()

    def on_sensor(self, smp) -> None:
        now = time.monotonic_ns()
        try:
            t = json.loads(smp.payload.to_bytes())["t"]
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            self.sensor.setdefault(round(float(t), 6), now)

    def stage(self, name: str):
        def on(smp) -> None:
            now = time.monotonic_ns()
            try:
                d = json.loads(smp.payload.to_bytes())
                s = round(float(d.get("sensor_t", 0.0)), 6)
            except (ValueError, TypeError, AttributeError):
                return
            with self.lock:
                self.first[name].setdefault(s, now)
                if name == "plan":
                    self.plans.append((now, int(d.get("swing", -1)), float(d.get("swing_time", 0.0)),
                                       float(d.get("solve_ms", 0.0)), str(d.get("status", ""))))
        return on

    def on_status(self, smp) -> None:
        try:
            d = json.loads(smp.payload.to_bytes())
        except ValueError:
            return
        if isinstance(d, dict) and "service" in d:
            self.status[d["service"]] = d


def _gp_model(tmp: Path) -> Path:
    """The lab's cached default-user model if there is one, else one trained now (~30 s)."""
    cached = Path("recordings/.lab/gp-default.json")
    if cached.exists():
        return cached.resolve()
    out = tmp / "gp-default.json"
    r = subprocess.run([sys.executable, "-m", "services.lab.train_default", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"GP training failed: {r.stderr.strip()[-300:]}")
    return out


def measure(duration_s: float, warmup_s: float = 10.0, extra_sets: list[str] = (), controller: str = "reactive",
            gp_model: str | None = None) -> dict:
    import zenoh

    rport = _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="swingsafe-bench-lab-"))
    model = Path(gp_model) if gp_model else _gp_model(tmp)
    args = [sys.executable, "-m", "services.cli", "up", "--services", SERVICES,
            "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={tmp / 'lab'}",
            "--set", f"rig.controller={controller}", "--set", f"lab.gp_model={model}",
            "--max-s", str(duration_s + warmup_s + 60)]
    for s in extra_sets:
        args += ["--set", s]
    env = dict(os.environ)
    env.pop("SWINGSAFE_LAB_SECRET", None)
    up = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                          start_new_session=True, cwd=str(tmp))
    obs = Observer()
    session = None
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{rport}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/timeout_ms", "20000")
        conf.insert_json5("connect/exit_on_failure", "true")
        session = zenoh.open(conf)
        subs = [session.declare_subscriber("swingsafe/sim0/sensors/imu", obs.on_sensor),
                session.declare_subscriber("swingsafe/sim0/estimate/leg", obs.stage("estimate")),
                session.declare_subscriber("swingsafe/sim0/predict/hip", obs.stage("predict")),
                session.declare_subscriber("swingsafe/sim0/plan/trajectory", obs.stage("plan")),
                session.declare_subscriber("swingsafe/sim0/status/*", obs.on_status)]
        time.sleep(warmup_s)
        with obs.lock:
            obs.sensor.clear()
            for d in obs.first.values():
                d.clear()
            obs.plans.clear()
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end and up.poll() is None:
            time.sleep(0.2)
        with obs.lock:
            sensor = dict(obs.sensor)
            first = {k: dict(v) for k, v in obs.first.items()}
            plans = list(obs.plans)
        status = dict(obs.status)
        for s in subs:
            s.undeclare()
    finally:
        if session is not None:
            session.close()
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
    out: dict = {"duration_s": duration_s, "controller": controller, "sensor_samples": len(sensor),
                 "sensor_rate_hz": round(len(sensor) / duration_s, 1)}
    for stage, d in first.items():
        lat = [(w - sensor[s]) / 1e6 for s, w in d.items() if s in sensor]
        out[f"{stage}_latency_ms_p50"] = _pct(lat, 50)
        out[f"{stage}_latency_ms_p99"] = _pct(lat, 99)
        out[f"{stage}_messages_matched"] = len(lat)
    # plan/trajectory.sensor_t is the planner's clock sample (sensors/joints); the pose behind the plan
    # is as old as estimate_latency says, so the slower of the two bounds the loop
    out["pipeline_latency_ms_p50"] = out["plan_latency_ms_p50"]
    out["pipeline_latency_ms_p99"] = out["plan_latency_ms_p99"]
    out["pose_path_latency_ms_p99"] = max(out["estimate_latency_ms_p99"], out["plan_latency_ms_p99"])
    out["plans"] = len(plans)
    reactive = [p for p in plans if p[4] in ("ok", "soft", "reused")]
    out["plans_reactive"] = len(reactive)
    out["planner_solve_ms_p50"] = _pct([p[3] for p in reactive], 50)
    out["planner_solve_ms_p99"] = _pct([p[3] for p in reactive], 99)
    out["planner_deadline_misses_solve"] = sum(1 for p in reactive if p[3] > PERIOD_MS)
    gaps = [(b[0] - a[0]) / 1e6 for a, b in zip(plans, plans[1:]) if a[1] == b[1]]
    out["planner_deadline_misses_gap"] = sum(1 for g in gaps if g > 1.5 * PERIOD_MS)
    out["planner_deadline_misses"] = out["planner_deadline_misses_solve"] + out["planner_deadline_misses_gap"]
    out["plan_interval_ms_p99"] = _pct(gaps, 99)
    pl = status.get("planning", {}).get("counters", {}) or {}
    for k in ("overruns", "deadline_misses", "fallbacks", "stale_inputs"):
        if k in pl:
            out[f"planning_status_{k}"] = pl[k]
    return out


def run(quick: bool) -> dict:
    return measure(20.0 if quick else 600.0)



if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
