"""The clinician's dashboard in the live lab (issue 7): estimate/leg → page latency, scene update
rate, and what three browsers cost the control services.

Starts ``swingsafe up`` (acquisition, estimation, prediction, planning and the dashboard; no
recorder) on a private router port, and watches the bus from one client session, one router hop
away like the dashboard.  Then, in one run, side by side:

* ``browsers_0``: nobody watches the page;
* ``wire_3``: three websocket clients that speak viser's protocol and take everything a browser is
  sent, without rendering it: what serving three browsers costs the dashboard and, through the
  shared CPU, the control services; a lab's browsers run on other machines;
* ``browsers_3``: three headless Chromium pages (separate browser contexts; the 3-D view at
  ``?fixedDpr=0.25``, this machine renders WebGL in software) at once, on this machine: the page
  latency, and the whole cost of three rendering browsers sharing the rig's 2 cores;
* (not ``quick``) ``browsers_0_again``: nobody again, so a drift in the machine's load (it is
  shared) shows up as a difference between the two quiet phases rather than as the browsers' effect.

Per phase, for each control service: CPU (% of one core, from /proc over the phase), and the
control path's latency (``sensor → estimate/leg`` and ``sensor → plan/trajectory``, the wall time
the observer receives the first message carrying ``sensor_t = s`` minus the wall time it received
the sensor sample ``t = s``), planner cycle time and 100 Hz deadline misses; the dashboard's CPU
and its scene updates per second (its ``status/dashboard`` counter).  With browsers, per page:
the latency from the observer receiving an ``estimate/leg`` to that estimate's rig time appearing
in the page (the header's ``#ss-est data-t``, recorded by a MutationObserver against the page's
wall clock; same machine, same clock), its p50/p95/p99, and how many distinct estimates per second
each page showed (the page-side scene rate: the header is sent in the same batch as the scene).
The dashboard's own share (bus → decode → tick → websocket) comes from ``data-sent``.

``quick``: 15 s per phase; otherwise 60 s.  The 1-minute load average is reported with each phase.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

SERVICES = ("acquisition", "estimation", "prediction", "planning", "dashboard")
CONTROL = ("acquisition", "estimation", "prediction", "planning")
PERIOD_MS = 10.0
HZ = os.sysconf("SC_CLK_TCK")

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SCENE_JS = """(show) => {
  for (const c of document.querySelectorAll('canvas')) {
    let w = c.parentElement;
    for (let i = 0; w && i < 4 && !(w.style.position === 'relative' && w.style.zIndex === '0'); i++) w = w.parentElement;
    if (w && w.style.zIndex === '0') { w.style.display = show ? '' : 'none'; return true; }
  }
  return false;
}"""
PAGE_JS = """(() => {
  window.__ss = []; let last = null;
  new MutationObserver(() => {
    const e = document.getElementById('ss-est'); if (!e) return;
    const t = e.dataset.t; if (t === last) return; last = t;
    window.__ss.push([parseFloat(t), (performance.timeOrigin + performance.now()) / 1000, parseFloat(e.dataset.sent)]);
  }).observe(document.body, {subtree: true, childList: true, characterData: true, attributes: true});
})()"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(xs, q) -> float:
    return round(float(np.percentile(xs, q)), 2) if len(xs) else float("nan")


def _ticks(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat") as f:
            st = f.read().rsplit(")", 1)[1].split()
        return int(st[11]) + int(st[12])
    except (OSError, IndexError, ValueError):
        return 0


def _descendants(root: int) -> list[int]:
    """Every process below ``root`` (the Chromium processes our playwright driver started)."""
    parent: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    out, frontier = [], [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return out


class Observer:
    """Arrival wall times of sensor samples, estimates and plans (zenoh's threads), plus heartbeats."""

    def __init__(self):
        self.lock = threading.Lock()
        self.sensor: dict[float, float] = {}
        self.est_first: dict[float, float] = {}     # sensor_t → first estimate carrying it
        self.est_by_t: dict[float, float] = {}      # estimate t → arrival (joined with the pages)
        self.plan_first: dict[float, float] = {}
        self.plans: list[tuple[float, int, float, str]] = []   # (wall, swing, solve_ms, status)
        self.status: dict[str, dict] = {}

    def clear(self) -> None:
        with self.lock:
            for d in (self.sensor, self.est_first, self.est_by_t, self.plan_first):
                d.clear()
            self.plans.clear()

    def on_sensor(self, smp) -> None:
        now = time.time()
        try:
            t = round(float(json.loads(smp.payload.to_bytes())["t"]), 6)
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            self.sensor.setdefault(t, now)

    def on_estimate(self, smp) -> None:
        now = time.time()
        try:
            d = json.loads(smp.payload.to_bytes())
            t = round(float(d["t"]), 6)
            s = round(float(d.get("sensor_t", d["t"])), 6)       # a batch's t is its newest sample's sensor time
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            self.est_by_t.setdefault(t, now)
            self.est_first.setdefault(s, now)

    def on_plan(self, smp) -> None:
        now = time.time()
        try:
            d = json.loads(smp.payload.to_bytes())
            s = round(float(d.get("sensor_t", 0.0)), 6)
        except (ValueError, TypeError, AttributeError):
            return
        with self.lock:
            self.plan_first.setdefault(s, now)
            self.plans.append((now, int(d.get("swing", -1)), float(d.get("solve_ms", 0.0)), str(d.get("status", ""))))

    def on_status(self, smp) -> None:
        try:
            d = json.loads(smp.payload.to_bytes())
        except ValueError:
            return
        if isinstance(d, dict) and "service" in d:
            d["_rx"] = time.time()
            self.status[d["service"]] = d

    def snapshot(self):
        with self.lock:
            return (dict(self.sensor), dict(self.est_first), dict(self.est_by_t), dict(self.plan_first),
                    list(self.plans))


def _control_path(obs: Observer) -> dict:
    sensor, est_first, _, plan_first, plans = obs.snapshot()
    est = [1e3 * (w - sensor[s]) for s, w in est_first.items() if s in sensor]
    plan = [1e3 * (w - sensor[s]) for s, w in plan_first.items() if s in sensor]
    gaps = [1e3 * (b[0] - a[0]) for a, b in zip(plans, plans[1:]) if a[1] == b[1]]
    reactive = [p for p in plans if p[3] in ("ok", "soft", "reused")]
    return {"estimate_latency_ms_p50": _pct(est, 50), "estimate_latency_ms_p99": _pct(est, 99),
            "plan_latency_ms_p50": _pct(plan, 50), "plan_latency_ms_p99": _pct(plan, 99),
            "planner_solve_ms_p50": _pct([p[2] for p in reactive], 50),
            "planner_solve_ms_p99": _pct([p[2] for p in reactive], 99),
            "planner_deadline_misses": sum(1 for p in reactive if p[2] > PERIOD_MS) + sum(1 for g in gaps if g > 1.5 * PERIOD_MS),
            "plans": len(plans), "plans_reactive": len(reactive), "sensor_rate_hz": None}


class _Wire:
    """n websocket clients that speak viser's protocol and read everything a browser would be sent,
    without rendering it: what serving n browsers costs the dashboard (and, through the CPU, the
    rig), apart from what the browsers themselves cost where they run."""
    kind = "wire"

    def __init__(self, url: str, n: int):
        import viser

        self.uri = url.replace("http://", "ws://")
        self.proto = f"viser-v{viser.__version__}"
        self.rows: list[list] = [[] for _ in range(n)]
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._run, args=(i,), daemon=True) for i in range(n)]
        for t in self.threads:
            t.start()

    def _run(self, i: int) -> None:
        import re

        import zstandard
        from websockets.sync.client import connect

        pat = re.compile(rb"id='ss-est' data-t='([0-9.]+)'")
        dz = zstandard.ZstdDecompressor()
        with connect(self.uri, subprotocols=[self.proto], max_size=None, open_timeout=60) as ws:
            while not self.stop.is_set():
                try:
                    frame = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                now = time.time()
                if not isinstance(frame, bytes) or len(frame) < 16:
                    continue
                n_in, n_c = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
                inner = dz.decompress(frame[16:16 + n_c], max_output_size=n_in)
                m = None
                for m in pat.finditer(inner):
                    pass
                if m is not None:
                    self.rows[i].append([float(m.group(1)), now, math.nan])

    def pids(self, lab_pid: int) -> list[int]:
        return []

    def reset(self) -> None:
        for r in self.rows:
            r.clear()

    def collect(self) -> list[list]:
        out = [list(r) for r in self.rows]
        self.reset()
        return out

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(5)


class _Pages:
    """Three (or n) headless Chromium pages on the dashboard, each in its own browser context."""
    kind = "page"

    def __init__(self, url: str, n: int):
        from playwright.sync_api import sync_playwright

        exe = shutil.which("chromium") or shutil.which("chromium-browser")
        if not exe:
            raise RuntimeError("Debian's chromium is not installed (apt-get install chromium)")
        self._pw = sync_playwright().start()
        self.browser = self._pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        self.pages = []
        # each page loads with its 3-D view held back (a page already drawing software WebGL slows the
        # next one's load on a loaded machine to minutes), then all three draw at once
        for _ in range(n):
            ctx = self.browser.new_context(viewport={"width": 1000, "height": 700})
            page = ctx.new_page()
            page.set_default_timeout(300000)
            page.goto(url + "/?fixedDpr=0.25", wait_until="commit", timeout=300000)
            page.wait_for_function("() => !!document.getElementById('ss-est') && document.querySelector('canvas')",
                                   timeout=300000, polling=250)
            page.evaluate(SCENE_JS, False)
            page.evaluate(PAGE_JS)
            self.pages.append(page)
        for page in self.pages:
            page.evaluate(SCENE_JS, True)

    def pids(self, lab_pid: int) -> list[int]:
        """Our browser's processes: everything below this process except the lab."""
        lab = set(_descendants(lab_pid)) | {lab_pid}
        return [p for p in _descendants(os.getpid()) if p not in lab]

    def reset(self) -> None:
        for p in self.pages:
            p.evaluate("() => window.__ss.splice(0)")

    def collect(self) -> list[list]:
        return [p.evaluate("() => window.__ss.splice(0)") for p in self.pages]

    def close(self) -> None:
        try:
            self.browser.close()
        finally:
            self._pw.stop()


def _phase(name: str, obs: Observer, pids: dict[str, int], duration_s: float, pages: _Pages | None,
           lab_pid: int) -> dict:
    # the supervisor restarts a crashed service: measure the process that runs now
    restarted = []
    for k in list(pids):
        pid = int(obs.status.get(k, {}).get("pid") or pids[k])
        if pid != pids[k]:
            restarted.append(k)
            pids[k] = pid
    dash0 = obs.status.get("dashboard", {}).get("counters", {}).get("scene_updates", math.nan)
    extra = pages.pids(lab_pid) if pages is not None else []
    t0_ticks = {k: _ticks(p) for k, p in pids.items()}
    b0 = sum(_ticks(p) for p in extra)
    if pages is not None:
        pages.reset()
    obs.clear()
    t0 = time.monotonic()
    time.sleep(duration_s)
    dt = time.monotonic() - t0
    cpu = {k: round(100.0 * (_ticks(p) - t0_ticks[k]) / HZ / dt, 1) for k, p in pids.items()}
    out: dict = {"duration_s": round(dt, 1), "load_avg_1min": float(open("/proc/loadavg").read().split()[0]),
                 "cpu_pct": cpu, "restarted_before": restarted,
                 "heartbeat_age_s": {k: round(time.time() - obs.status.get(k, {}).get("_rx", -math.inf), 1)
                                     for k in SERVICES}}
    if pages is not None and pages.kind == "page":
        out["cpu_pct"]["chromium_all"] = round(100.0 * (sum(_ticks(p) for p in extra) - b0) / HZ / dt, 1)
    ctl = _control_path(obs)
    sensor, _, est_by_t, _, _ = obs.snapshot()
    ctl["sensor_rate_hz"] = round(len(sensor) / dt, 1)
    out["control"] = ctl
    st = obs.status.get("acquisition", {})
    out["acquisition_status"] = {"rate_hz": st.get("rate_hz"), "lateness_ms_p99": st.get("lateness_ms")}
    dash1 = obs.status.get("dashboard", {}).get("counters", {}).get("scene_updates", math.nan)
    out["dashboard_scene_updates_per_s"] = round((dash1 - dash0) / dt, 1)
    if pages is not None:
        lat, share, rates = [], [], []
        for rows in pages.collect():
            rates.append(round(len(rows) / dt, 1))
            for t, seen, sent in rows:
                w = est_by_t.get(round(t, 6))
                if w is not None:
                    lat.append(1e3 * (seen - w))
                    if math.isfinite(sent):
                        share.append(1e3 * (sent - w))
        k = pages.kind
        out[k] = {f"estimate_to_{k}_ms_p50": _pct(lat, 50), f"estimate_to_{k}_ms_p95": _pct(lat, 95),
                  f"estimate_to_{k}_ms_p99": _pct(lat, 99), f"estimate_to_{k}_ms_max": _pct(lat, 100),
                  "samples": len(lat), "updates_per_s": rates}
        if share:
            out[k].update({"dashboard_share_ms_p50": _pct(share, 50), "dashboard_share_ms_p99": _pct(share, 99)})
    print(f"bench_web: {name}: {json.dumps(out)}", file=sys.stderr, flush=True)
    return out


def measure(phase_s: float, browsers: int = 3, again: bool = True, warmup_s: float = 10.0,
            gp_model: str | None = None) -> dict:
    import zenoh

    from bench.bench_lab import _gp_model

    rport, port = _free_port(), _free_port()
    tmp = Path(tempfile.mkdtemp(prefix="swingsafe-bench-web-"))
    model = Path(gp_model) if gp_model else _gp_model(tmp)
    total = 3600.0           # up stops itself after this (a safety net; measure() stops it when done)
    args = [sys.executable, "-m", "services.cli", "up", "--services", ",".join(SERVICES), "--port", str(port),
            "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={tmp / 'lab'}",
            "--set", f"lab.gp_model={model}", "--set", "dashboard.passcode=bench-web", "--set", "rig.controller=reactive",
            "--max-s", str(total)]
    env = dict(os.environ)
    env.pop("SWINGSAFE_LAB_SECRET", None)
    from services.lab.child import dies_with_parent

    # SIGTERM when this process dies, however (SIGKILL included): up then stops its lab cleanly
    up = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                          start_new_session=True, cwd=str(tmp), preexec_fn=dies_with_parent(signal.SIGTERM))
    obs = Observer()
    session = pages = None
    out: dict = {"phase_s": phase_s, "browsers": browsers, "url": f"http://127.0.0.1:{port}"}
    try:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{rport}"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/timeout_ms", "20000")
        conf.insert_json5("connect/exit_on_failure", "true")
        session = zenoh.open(conf)
        # the batches: each is sent on the tick of its newest sample, whose t it carries
        subs = [session.declare_subscriber("swingsafe/sim0/sensors/batch", obs.on_sensor),
                session.declare_subscriber("swingsafe/sim0/estimate/batch", obs.on_estimate),
                session.declare_subscriber("swingsafe/sim0/plan/trajectory", obs.on_plan),
                session.declare_subscriber("swingsafe/sim0/status/*", obs.on_status)]
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and up.poll() is None:
            if all(s in obs.status and obs.status[s].get("pid") for s in SERVICES) and obs.snapshot()[2]:
                break
            time.sleep(0.5)
        else:
            raise RuntimeError(f"the lab did not come up (heartbeats from {sorted(obs.status)})")
        pids = {s: int(obs.status[s]["pid"]) for s in SERVICES}

        def ph(name: str, clients) -> dict:
            r = _phase(name, obs, pids, phase_s, clients, up.pid)
            r["lab_exit_code"] = up.poll()            # None: the lab was running at the phase's end
            return r

        time.sleep(warmup_s)
        out["browsers_0"] = ph("browsers_0", None)
        try:
            wire = _Wire(out["url"], browsers)
            time.sleep(5.0)
            out[f"wire_{browsers}"] = ph(f"wire_{browsers}", wire)
            wire.close()
        except Exception as e:  # noqa: BLE001 - one failed phase must not hide the others
            out[f"wire_{browsers}"] = {"error": f"{type(e).__name__}: {e}"[:300]}
        try:
            t = time.monotonic()
            pages = _Pages(out["url"], browsers)
            out["pages_loaded_s"] = round(time.monotonic() - t, 1)
            time.sleep(10.0)                  # a page that has just loaded first works through its backlog
            out[f"browsers_{browsers}"] = ph(f"browsers_{browsers}", pages)
        except Exception as e:  # noqa: BLE001 - e.g. a page that never loads on a saturated machine
            out[f"browsers_{browsers}"] = {"error": f"{type(e).__name__}: {e}"[:300]}
        finally:
            if pages is not None:
                pages.close()
                pages = None
        if again:
            time.sleep(3.0)
            out["browsers_0_again"] = ph("browsers_0_again", None)
        for s in subs:
            s.undeclare()
    finally:
        if pages is not None:
            pages.close()
        if session is not None:
            session.close()
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
    for k, v in out.items():
        if k.startswith(("browsers_", "wire_")) and isinstance(v, dict) and "error" not in v \
                and not v.get("control", {}).get("sensor_rate_hz"):
            v["error"] = "no sensor samples in this phase: the lab was not running (starved or stopped)"
    return _summary(out, browsers)


def _summary(out: dict, n: int) -> dict:
    """Flat figures for ``swingsafe bench`` (the phases stay in ``phases``)."""
    quiet, wire, busy = out["browsers_0"], out.get(f"wire_{n}", {}), out.get(f"browsers_{n}", {})
    page, ws = busy.get("page", {}), wire.get("wire", {})
    flat: dict = {
        "estimate_to_page_ms_p50": page.get("estimate_to_page_ms_p50"),
        "estimate_to_page_ms_p95": page.get("estimate_to_page_ms_p95"),
        "estimate_to_page_ms_p99": page.get("estimate_to_page_ms_p99"),
        "dashboard_share_ms_p50": page.get("dashboard_share_ms_p50"),
        "dashboard_share_ms_p99": page.get("dashboard_share_ms_p99"),
        "page_updates_per_s_min": min(page.get("updates_per_s") or [float("nan")]),
        "estimate_to_wire_ms_p50": ws.get("estimate_to_wire_ms_p50"),
        "estimate_to_wire_ms_p99": ws.get("estimate_to_wire_ms_p99"),
        "wire_updates_per_s_min": min(ws.get("updates_per_s") or [float("nan")]),
    }
    for label, ph in (("0", quiet), (f"wire{n}", wire), (f"browsers{n}", busy)):
        if "error" in ph:
            flat[f"error_{label}"] = ph["error"]
            continue
        flat[f"dashboard_scene_updates_per_s_{label}"] = ph["dashboard_scene_updates_per_s"]
        for s in SERVICES:
            flat[f"{s}_cpu_pct_{label}"] = ph["cpu_pct"][s]
        for k in ("estimate_latency_ms_p99", "plan_latency_ms_p99", "planner_deadline_misses"):
            flat[f"{k}_{label}"] = ph["control"][k]
        flat[f"load_avg_{label}"] = ph["load_avg_1min"]
    flat[f"chromium_cpu_pct_browsers{n}"] = busy.get("cpu_pct", {}).get("chromium_all")
    flat["phases"] = {k: v for k, v in out.items() if k.startswith("browsers_")}
    flat["pages_loaded_s"] = out.get("pages_loaded_s")
    return flat


def run(quick: bool) -> dict:
    return measure(15.0 if quick else 60.0, again=not quick)


if __name__ == "__main__":
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
