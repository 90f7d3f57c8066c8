"""Pipeline latency in the live lab (issue 9): rig sample → estimation → prediction → planning → rig.

Starts ``swingsafe up`` with the control services (acquisition, estimation, prediction,
planning; no dashboard, no recorder; ``services=`` / ``--services`` for others) on a private
router port, with the lab's configuration (``--set k=v``, e.g. ``lab.rt_priority=20``).

Every zenoh session of the lab stamps its puts with its clock (``timestamping`` in
:func:`services.common.bus.zenoh_config`), so each sample carries the wall time at which its
service published it.  All the processes share one clock (one machine).  Two helper processes
watch the bus, each in a session and process of its own:

* the *watch* stands where the rig is (a client of the router, with the rig's priority) and
  notes when each ``plan/trajectory`` arrives;
* the *tap* reads the publish times of every ``sensors/imu``, ``sensors/joints``,
  ``estimate/leg`` and ``predict/hip`` sample (zenoh's channels hold what it has not read yet,
  so a busy tap never holds up the router).

Per hop (``*_ms_p50`` / ``_p99`` / ``_max``, and ``_n``):

* ``estimation_hop``: sensor sample ``t`` published → ``estimate/leg`` with ``t`` published;
* ``prediction_hop``: ``estimate/leg`` ``s`` published → the first ``predict/hip`` built on it;
* ``planning_hop``: ``sensors/joints`` ``t`` (the planner's clock) published → the plan of that
  cycle published;
* ``delivery``: plan published → plan at the rig;
* ``pipeline`` (the headline): the sensor sample behind the pose the plan was computed from
  published → that plan at the rig.  The plan does not name its pose; the pose is taken as the
  newest ``estimate/leg`` published at least one delivery time (this run's median plan
  delivery, one service → router → service trip) before the planner's cycle began (plan
  published minus its ``solve_ms``).  ``pose_age_ms`` is the rig time from that pose to the cycle.
* ``loop``: ``sensors/joints`` ``t`` published → the plan of that cycle at the rig.

Planner deadlines at 100 Hz, over the cycles of reactive swings: ``late`` (the plan reached the
rig more than one period after its cycle's joints sample was published), ``gap`` (more than 1.5
periods between consecutive plans of one swing: a cycle skipped), ``solve`` (its own cycle time
over the period) and ``stale_pose`` (the planner found no pose under 20 ms old and fell back).
``deadline_misses`` is ``late + gap + stale_pose``.  Also: the load average before and after,
each service's CPU use, and its heartbeat counters.

``--pin-control-core`` (issue 23): the control services (router, estimation, prediction, planning) are pinned to
CPU 0 and the rest (the rig's acquisition, recorder, dashboard, and this bench's watch and tap) to CPU 1, with
``taskset -a`` (every thread) as soon as they run; ``pinned`` in the output says which process went where.

``quick``: 20 s of walking; otherwise 10 minutes (the issue's figure); or ``SWINGSAFE_BENCH_LAB_S``
seconds, or ``python -m bench.bench_lab --seconds S``.  As a ``swingsafe bench`` stage the lab runs twice: with the
compiled kernels and (``reference_*``, ≤ 60 s) with the numpy references (``ekf.kernel``/``planner.kernel``).  ``SWINGSAFE_BENCH_LAB_SETS`` (comma-separated
``k=v``) configures the lab of ``swingsafe bench``.
"""
from __future__ import annotations

import argparse
import array
import bisect
import functools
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

import msgspec
import numpy as np

SERVICES = "acquisition,estimation,prediction,planning"
PERIOD_MS = 10.0
REACTIVE_OK = ("ok", "soft", "reused")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats(name: str, xs) -> dict:
    a = np.asarray(xs, float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {f"{name}_ms_p50": float("nan"), f"{name}_ms_p99": float("nan"), f"{name}_ms_max": float("nan"),
                f"{name}_n": 0}
    return {f"{name}_ms_p50": round(float(np.median(a)), 3), f"{name}_ms_p99": round(float(np.percentile(a, 99)), 3),
            f"{name}_ms_max": round(float(a.max()), 3), f"{name}_n": int(a.size)}


class _T(msgspec.Struct):
    t: float


class _Est(msgspec.Struct):
    t: float
    sensor_t: float = 0.0


class _Plan(msgspec.Struct):
    t: float
    swing: int
    controller: str
    status: str
    solve_ms: float = 0.0
    sensor_t: float = 0.0


# A sensors/batch goes out on the tick of its newest frame, an estimate/batch with that tick's pose
# as its newest sample: each batch's publish time is its newest sample's.
TAPPED = ("sensors/batch", "estimate/batch", "predict/hip")


class Tap:
    """Publish times of every sample of the 1 kHz topics, in its own process (``python -m bench.bench_lab --tap``).

    The samples wait in zenoh's own channels (no Python on zenoh's threads, so a busy tap never
    holds up the router) and are drained every 20 ms.  Arrival times do not matter here: only
    the publishers' clocks, which the samples carry.
    """

    def __init__(self, session, rig: str = "sim0"):
        import zenoh

        self.rec = False
        self.cols = {n: {"t": array.array("d"), "sensor_t": array.array("d"), "pub": array.array("q")} for n in TAPPED}
        self.decoders = {n: msgspec.json.Decoder(_Est if n == "predict/hip" else _T) for n in TAPPED}
        self.subs = {n: session.declare_subscriber(f"swingsafe/{rig}/{n}", zenoh.handlers.FifoChannel(1 << 20))
                     for n in TAPPED}
        self.unstamped = 0
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._drain_loop, daemon=True)
        self.thread.start()

    def _drain_loop(self) -> None:
        while not self.stop.wait(0.02):
            self.drain()
        self.drain()

    def drain(self) -> None:
        with self.lock:
            for n, sub in self.subs.items():
                c, dec = self.cols[n], self.decoders[n]
                t_, s_, p_ = c["t"], c["sensor_t"], c["pub"]
                while True:
                    smp = sub.try_recv()
                    if smp is None:
                        break
                    if not self.rec:
                        continue
                    ts = smp.timestamp
                    if ts is None:
                        self.unstamped += 1
                        continue
                    try:
                        m = dec.decode(smp.payload.to_bytes())
                    except msgspec.DecodeError:
                        continue
                    t_.append(m.t)
                    s_.append(getattr(m, "sensor_t", 0.0) or m.t)
                    p_.append(ts.get_time_as_ntp64().as_nanos())

    def start(self) -> None:
        self.drain()
        with self.lock:
            for c in self.cols.values():
                for a in c.values():
                    del a[:]
            self.rec = True

    def finish(self, path: str) -> None:
        self.drain()
        with self.lock:
            self.rec = False
            arrays = {f"{n}|{k}": np.frombuffer(a, np.float64 if a.typecode == "d" else np.int64).copy()
                      for n, c in self.cols.items() for k, a in c.items()}
        arrays["unstamped"] = np.array([self.unstamped])
        np.savez(path, **arrays)
        self.stop.set()
        self.thread.join(5)
        for sub in self.subs.values():
            sub.undeclare()


def tap_main(endpoint: str, out: str) -> int:
    """The tap process: ``rec`` on stdin starts recording, ``stop`` writes ``out`` (.npz) and exits."""
    import zenoh

    from services.common.bus import zenoh_config

    conf = zenoh_config("client", connect=endpoint)
    conf.insert_json5("connect/timeout_ms", "120000")
    conf.insert_json5("connect/exit_on_failure", "true")
    with zenoh.open(conf) as session:
        tap = Tap(session)
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "rec":
                tap.start()
                print("recording", flush=True)
            elif line.strip() == "stop":
                tap.finish(out)
                print("done", flush=True)
                break
        else:
            tap.finish(out)
    return 0


def watch_main(endpoint: str, out: str) -> int:
    """The rig-side process: plan arrivals; ``rec`` / ``stop`` on stdin; writes ``out`` (JSON)."""
    import zenoh

    from services.common.bus import zenoh_config

    conf = zenoh_config("client", connect=endpoint)
    conf.insert_json5("connect/timeout_ms", "120000")
    conf.insert_json5("connect/exit_on_failure", "true")
    watch = PlanWatch()
    with zenoh.open(conf) as session:
        subs = watch.attach(session)
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "rec":
                watch.rec = True
                print("recording", flush=True)
            elif line.strip() == "stop":
                break
        watch.rec = False
        for sub in subs:
            sub.undeclare()
    with open(out, "w") as f:
        json.dump({"plans": [[a, p, b.decode()] for a, p, b in watch.plans], "status": watch.status,
                   "status0": watch.status0, "backlog_max": watch.backlog_max, "unstamped": watch.unstamped}, f)
    print("done", flush=True)
    return 0


class PlanWatch:
    """The rig's side: when each plan arrives (wall ns), in a lean session of the bench process."""

    def __init__(self):
        self.rec = False
        self.plans: list[tuple[int, int, bytes]] = []        # (arrival, publish, payload)
        self.status: dict[str, dict] = {}
        self.status0: dict[str, dict] = {}       # each service's first heartbeat while recording
        self.backlog_max: dict[str, float] = {}  # the largest input backlog a heartbeat showed while recording
        self.unstamped = 0

    def attach(self, session, rig: str = "sim0") -> list:
        plans = self.plans

        def on_plan(smp) -> None:
            arr = time.time_ns()
            if not self.rec:
                return
            ts = smp.timestamp
            if ts is None:
                self.unstamped += 1
                return
            plans.append((arr, ts.get_time_as_ntp64().as_nanos(), smp.payload.to_bytes()))

        def on_status(smp) -> None:
            try:
                d = msgspec.json.decode(smp.payload.to_bytes())
            except msgspec.DecodeError:
                return
            if isinstance(d, dict) and isinstance(d.get("service"), str):
                svc = d["service"]
                self.status[svc] = d
                if self.rec:
                    self.status0.setdefault(svc, d)
                    b = (d.get("counters") or {}).get("backlog", 0.0)
                    self.backlog_max[svc] = max(self.backlog_max.get(svc, 0.0), float(b))
        return [session.declare_subscriber(f"swingsafe/{rig}/plan/trajectory", on_plan),
                session.declare_subscriber(f"swingsafe/{rig}/status/*", on_status)]

    @staticmethod
    def decoded(plans) -> list[tuple]:
        """(publish, arrival, swing, controller, status, solve_ms, sensor_t, t) per plan."""
        dec = msgspec.json.Decoder(_Plan)
        out = []
        for arr, pub, payload in list(plans):
            try:
                m = dec.decode(payload)
            except msgspec.DecodeError:
                continue
            out.append((pub, arr, m.swing, m.controller, m.status, m.solve_ms, m.sensor_t, m.t))
        return out


def load_tap(path: str) -> tuple[dict[str, dict[str, np.ndarray]], int]:
    z = np.load(path)
    cols: dict[str, dict[str, np.ndarray]] = {}
    for key in z.files:
        if "|" in key:
            n, k = key.split("|")
            cols.setdefault(n, {})[k] = z[key]
    for c in cols.values():
        n = min(len(a) for a in c.values())
        for k in c:
            c[k] = c[k][:n].astype(np.float64)
    return cols, int(z["unstamped"][0])


def _by_t(cols: dict[str, np.ndarray], key: str = "t") -> dict[float, int]:
    """rig time (rounded to µs) → index of its first sample."""
    out: dict[float, int] = {}
    for i, t in enumerate(np.round(cols[key], 6).tolist()):
        out.setdefault(t, i)
    return out


def analyse(cols: dict[str, dict[str, np.ndarray]], plans: list[tuple], duration_s: float) -> dict:
    sens, est, pred = (cols[n] for n in TAPPED)
    imu = joints = sens          # the frame of each batch's newest tick (see TAPPED)
    out: dict = {"sensor_batches": int(sens["t"].size), "estimate_batches": int(est["t"].size)}
    imu_i, joints_i, est_i = _by_t(imu), _by_t(joints), _by_t(est, "sensor_t")
    ms = 1e-6

    # estimation hop: the newest frame of a tick published → its estimate published (in that tick's batch)
    hop = [(est["pub"][i] - imu["pub"][imu_i[s]]) * ms for s, i in est_i.items() if s in imu_i]
    out.update(_stats("estimation_hop", hop))
    # prediction hop (first forecast built on each pose)
    first_pred: dict[float, int] = {}
    for i, s in enumerate(np.round(pred["sensor_t"], 6).tolist()):
        first_pred.setdefault(s, i)
    out.update(_stats("prediction_hop", [(pred["pub"][i] - est["pub"][est_i[s]]) * ms
                                         for s, i in first_pred.items() if s in est_i]))
    # one trip service → router → service, as the plans show it (publish → arrival at the rig)
    reactive = [p for p in plans if p[3] == "reactive"]
    d_ns = float(np.median([p[1] - p[0] for p in reactive])) if reactive else 0.0

    # estimates in publish order, for "the newest pose published before τ"
    order = np.argsort(est["pub"], kind="stable")
    est_pub_sorted = est["pub"][order]
    est_s_sorted = est["sensor_t"][order]
    est_pub_list = est_pub_sorted.tolist()

    ok = [p for p in reactive if p[4] in REACTIVE_OK]
    plan_hop, delivery, loop, pipeline, pose_age = [], [], [], [], []
    late = 0
    for pub, arr, swing, ctl, status, solve_ms, sensor_t, t in reactive:
        j = joints_i.get(round(sensor_t, 6))
        if j is not None:
            plan_hop.append((pub - joints["pub"][j]) * ms)
            lp = (arr - joints["pub"][j]) * ms
            loop.append(lp)
            late += int(lp > PERIOD_MS)
        delivery.append((arr - pub) * ms)
        if status not in REACTIVE_OK:
            continue
        cycle_start = pub - solve_ms / ms
        k = bisect.bisect_right(est_pub_list, cycle_start - d_ns) - 1
        if k < 0:
            continue
        s = round(float(est_s_sorted[k]), 6)
        if s in imu_i:
            pipeline.append((arr - imu["pub"][imu_i[s]]) * ms)
            pose_age.append((sensor_t - s) * 1e3)
    out.update(_stats("pipeline", pipeline))
    out.update(_stats("loop", loop))
    out.update(_stats("planning_hop", plan_hop))
    out.update(_stats("delivery", delivery))
    out.update(_stats("pose_age", pose_age))
    out["plans"] = len(plans)
    out["plans_reactive"] = len(reactive)
    out["plans_reactive_ok"] = len(ok)
    statuses: dict[str, int] = {}
    for p in reactive:
        statuses[p[4]] = statuses.get(p[4], 0) + 1
    out["plan_status"] = statuses
    out.update(_stats("planner_solve", [p[5] for p in ok]))
    gaps = [(b[0] - a[0]) * ms for a, b in zip(reactive, reactive[1:]) if a[2] == b[2]]
    out.update(_stats("plan_interval", gaps))
    misses = {"late": late, "gap": int(sum(1 for g in gaps if g > 1.5 * PERIOD_MS)),
              "solve": int(sum(1 for p in ok if p[5] > PERIOD_MS)), "stale_pose": statuses.get("stale_pose", 0)}
    out["deadline_misses_by_kind"] = misses
    out["deadline_misses"] = misses["late"] + misses["gap"] + misses["stale_pose"]
    out["pipeline_over_5ms"] = int(sum(1 for x in pipeline if x > 5.0))
    return out


def _gp_model(tmp: Path) -> Path:
    """The lab's cached default-user model if there is one, else one trained now (~30 s)."""
    cached = Path("recordings/.lab/gp-default.json")
    if cached.exists():
        return cached.resolve()
    out = tmp / "gp-default.json"
    from services.lab.child import dies_with_parent

    r = subprocess.run([sys.executable, "-m", "services.lab.train_default", "--out", str(out)],
                       capture_output=True, text=True, timeout=600, preexec_fn=dies_with_parent(signal.SIGKILL))
    if r.returncode != 0:
        raise RuntimeError(f"GP training failed: {r.stderr.strip()[-300:]}")
    return out


def _cpu_s(pid: int) -> float | None:
    from services.lab.supervisor import cpu_seconds

    return cpu_seconds(pid)


def _children(up_pid: int) -> dict[str, int]:
    """service (or router) → pid, from /proc."""
    from services.lab.supervisor import descendants

    out = {}
    for pid in descendants(up_pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except OSError:
            continue
        argv = [a.decode(errors="replace") for a in argv]
        if "service" in argv and argv.index("service") + 1 < len(argv):
            out[argv[argv.index("service") + 1]] = pid
        elif "services.lab.router" in argv:
            out["router"] = pid
    return out


CONTROL = ("router", "estimation", "prediction", "planning")


def pin(pids: dict[str, int], control_cpu: int = 0, other_cpu: int = 1) -> dict[str, int]:
    """``taskset -a -p``: the control services (:data:`CONTROL`) on ``control_cpu``, every other process named in
    ``pids`` on ``other_cpu``; returns name → CPU for the processes pinned."""
    done = {}
    for name, pid in pids.items():
        cpu = control_cpu if name in CONTROL else other_cpu
        r = subprocess.run(["taskset", "-a", "-p", "-c", str(cpu), str(pid)], capture_output=True, text=True)
        if r.returncode == 0:
            done[name] = cpu
    return done


def _child_priority(p) -> None:          # between fork and exec
    from services.lab import priority

    priority.apply(p)


def measure(duration_s: float, warmup_s: float = 10.0, extra_sets: list[str] = (), controller: str = "reactive",
            gp_model: str | None = None, services: str = SERVICES, lab_root: str | None = None,
            rig_priority=None, pin_control_core: bool = False) -> dict:
    """One run; ``lab_root``: the source tree ``up`` runs from (another version of the lab, for a
    before/after comparison; the helpers are this one's), ``rig_priority``: the watch's priority
    (default: the rig's under this configuration)."""
    from services.lab import priority
    from services.lab.child import dies_with_parent

    rport = _free_port()
    endpoint = f"tcp/127.0.0.1:{rport}"
    tmp = Path(tempfile.mkdtemp(prefix="swingsafe-bench-lab-"))
    model = Path(gp_model) if gp_model else _gp_model(tmp)
    args = [sys.executable, "-m", "services.cli", "up", "--services", services, "--port", str(_free_port()),
            "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={tmp / 'lab'}",
            "--set", f"rig.controller={controller}", "--set", f"lab.gp_model={model}",
            "--max-s", str(duration_s + warmup_s + 120)]
    for s in extra_sets:
        args += ["--set", s]
    env = dict(os.environ)
    env.pop("SWINGSAFE_LAB_SECRET", None)
    root = Path(__file__).resolve().parents[1]
    env_up = dict(env, PYTHONPATH=str(lab_root or root) + os.pathsep + env.get("PYTHONPATH", ""))
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    load0 = os.getloadavg()
    # SIGTERM when this process dies, however (SIGKILL included): up then stops its lab cleanly
    up = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env_up,
                          start_new_session=True, cwd=str(tmp), preexec_fn=dies_with_parent(signal.SIGTERM))
    lab_cfg = _lab_cfg(extra_sets)
    rig = rig_priority if rig_priority is not None else priority.for_service("acquisition", lab_cfg)
    tap_out, watch_out = tmp / "tap.npz", tmp / "watch.json"

    def child(argv, prio):
        # each in a session of its own, like the lab's children.  The watch has the rig's priority (it
        # stands where the rig is); the tap the control path's nice value but never real-time (it only
        # reads publish times, zenoh's channels hold what it has not decoded yet) -- not less, or its
        # link to the router would back up and hold up the lab (reliable topics block)
        return subprocess.Popen([sys.executable, "-m", "bench.bench_lab", *argv], env=env, cwd=str(root),
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=dies_with_parent(signal.SIGKILL, functools.partial(_child_priority, prio)))

    tap = child(["--tap", endpoint, str(tap_out)], priority.Priority(nice=rig.nice))
    watch = child(["--watch", endpoint, str(watch_out)], rig)
    cpu: dict[str, float] = {}
    took = 0.0
    try:
        for p in (tap, watch):
            ln = p.stdout.readline().strip()
            if not ln.startswith("ready"):
                raise RuntimeError(f"a bench helper did not start: {ln!r}")
        t_warm = time.monotonic() + warmup_s
        if pin_control_core:
            want = set(services.split(",")) | {"router"}
            while time.monotonic() < t_warm and not want <= set(_children(up.pid)):
                time.sleep(0.2)
            pinned = pin({**_children(up.pid), "bench_watch": watch.pid, "bench_tap": tap.pid})
        time.sleep(max(0.0, t_warm - time.monotonic()))
        kids = _children(up.pid)
        c0 = {n: _cpu_s(p) for n, p in kids.items()}
        for p in (tap, watch):
            p.stdin.write("rec\n")
            p.stdin.flush()
        for p in (tap, watch):
            p.stdout.readline()
        t0 = time.monotonic()
        t_end = t0 + duration_s
        while time.monotonic() < t_end and up.poll() is None:
            time.sleep(0.2)
        for p in (watch, tap):
            p.stdin.write("stop\n")
            p.stdin.flush()
        took = time.monotonic() - t0
        for n, p in kids.items():
            c1 = _cpu_s(p)
            if c0.get(n) is not None and c1 is not None:
                cpu[n] = round(100.0 * (c1 - c0[n]) / took, 1)
        for p in (watch, tap):
            try:
                p.wait(180)
            except subprocess.TimeoutExpired:
                pass
    finally:
        for p, sig in ((tap, signal.SIGTERM), (watch, signal.SIGTERM), (up, signal.SIGINT)):
            if p.poll() is None:
                p.send_signal(sig)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    if not tap_out.exists() or not watch_out.exists():
        raise RuntimeError("a bench helper wrote nothing")
    cols, unstamped = load_tap(str(tap_out))
    w = json.loads(watch_out.read_text())
    status = w["status"]
    out: dict = {"duration_s": round(took, 1), "controller": controller, "services": services, "sets": list(extra_sets),
                 "loadavg_before": [round(x, 2) for x in load0], "loadavg_after": [round(x, 2) for x in os.getloadavg()]}
    out.update(analyse(cols, PlanWatch.decoded((a, p, b.encode()) for a, p, b in w["plans"]), took))
    out.update(_rates(w["status0"], status))
    out["backlog_max"] = w["backlog_max"]
    out["unstamped_samples"] = unstamped + w["unstamped"]
    out["rig_priority"] = rig.describe()
    out["cpu_percent"] = cpu
    out["cpu_percent_control"] = round(sum(v for k, v in cpu.items() if k in CONTROL), 1)
    if pin_control_core:
        out["pinned"] = pinned
    for svc in ("acquisition", "estimation", "prediction", "planning"):
        c = (status.get(svc) or {}).get("counters") or {}
        keep = {k: v for k, v in c.items() if k in ("overruns", "backlog", "handler_errors", "tick_errors", "fallbacks",
                                                   "stale_pose", "plans", "step_p50_us", "step_p99_us")}
        if keep:
            out[f"status_{svc}"] = keep
    return out


def _rates(first: dict, last: dict) -> dict:
    """Sample rates from the services' own counters between two heartbeats (every sample, not the tap's)."""
    out = {}
    for name, svc, counter in (("sensor", "acquisition", "published.sensors/frame"),
                               ("estimate", "estimation", "published.estimate/leg")):
        a, b = first.get(svc), last.get(svc)
        if not a or not b or b["wall_time"] <= a["wall_time"]:
            continue
        n = b["counters"].get(counter, 0.0) - a["counters"].get(counter, 0.0)
        out[f"{name}_samples"] = int(n)
        out[f"{name}_rate_hz"] = round(n / (b["wall_time"] - a["wall_time"]), 1)
    return out


def _lab_cfg(sets):
    from services.common.config import Config

    from services.common.config import registry

    return Config.load(None, [s for s in sets if s.startswith("lab.") and s.split("=", 1)[0] in registry()])


def default_seconds(quick: bool) -> float:
    env = os.environ.get("SWINGSAFE_BENCH_LAB_S", "")
    if env:
        return float(env)
    return 20.0 if quick else 600.0


REFERENCE_SETS = ["ekf.kernel=reference", "planner.kernel=reference"]


def run(quick: bool) -> dict:
    """The lab with the compiled kernels, then (issue 23: reference against compiled) with the numpy references
    (``reference_*``, at most 60 s of walking)."""
    sets = [x.strip() for x in os.environ.get("SWINGSAFE_BENCH_LAB_SETS", "").split(",") if x.strip()]
    secs = default_seconds(quick)
    out = measure(secs, extra_sets=sets)
    ref = measure(min(secs, 60.0), extra_sets=sets + REFERENCE_SETS)
    for k, v in ref.items():
        out[f"reference_{k}"] = v
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--tap"]:
        return tap_main(argv[1], argv[2])
    if argv[:1] == ["--watch"]:
        return watch_main(argv[1], argv[2])
    ap = argparse.ArgumentParser(prog="python -m bench.bench_lab")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--warmup", type=float, default=10.0)
    ap.add_argument("--gp", default=None, help="GP model (default: the lab's cached one, or trained now)")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--services", default=SERVICES)
    ap.add_argument("--pin-control-core", action="store_true",
                    help="router, estimation, prediction, planning on CPU 0; the rig and the rest on CPU 1 (taskset)")
    a = ap.parse_args(argv)
    secs = a.seconds if a.seconds is not None else default_seconds(a.quick)
    print(json.dumps(measure(secs, a.warmup, a.sets, gp_model=a.gp, services=a.services,
                             pin_control_core=a.pin_control_core), indent=2, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
