"""Fault: a network partition between two hosts (network namespaces joined by a veth pair).

Host A runs the lab router (the lab configuration: TLS, users, ACL), acquisition, estimation
and prediction; host B runs planning and the dashboard, as clients of A's router over the
veth. The test cuts the link for a few seconds: the rig on A must fall back to minimum jerk
and say so, no measured joint may be NaN or out of range; when the link returns, plans
come back, the rig leaves its fallback, and B's services are seen again.
"""
from __future__ import annotations

import functools
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.common.config import Config
from services.lab.child import dies_with_parent
from services.lab import priority
from services.lab.provision import provision

pytestmark = [pytest.mark.fault, pytest.mark.netns, pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[2]
A_IP, B_IP = "10.231.0.1", "10.231.0.2"      # only ever inside the namespaces made here
PORT = 17447


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def hosts():
    tag = secrets.token_hex(3)
    a, b = f"ssA{tag}", f"ssB{tag}"
    va, vb = f"va{tag}", f"vb{tag}"
    made = []
    try:
        for ns in (a, b):
            _ip("netns", "add", ns)
            made.append(ns)
        _ip("link", "add", va, "type", "veth", "peer", "name", vb)
        _ip("link", "set", va, "netns", a)
        _ip("link", "set", vb, "netns", b)
        for ns, dev, addr in ((a, va, A_IP), (b, vb, B_IP)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield {"A": a, "B": b, "va": va, "vb": vb}
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


class Child:
    """A process in its own group with its output in a file (a full pipe would block a service).

    ``nice``: its priority, as ``swingsafe up`` gives it (the process and its session's autogroup),
    so that on a loaded machine the control path runs as it does in the lab."""

    def __init__(self, args, env, cwd, log: Path, pipe: bool = False, nice: int | None = None):
        e = dict(os.environ)
        e.update(env)
        self.log = log
        self._f = open(log, "wb")
        prio = functools.partial(priority.apply, priority.Priority(nice=nice)) if nice is not None else None
        self.p = subprocess.Popen(args, env=e, cwd=cwd, start_new_session=True, text=pipe,
                                  preexec_fn=dies_with_parent(signal.SIGKILL, prio),
                                  stdout=subprocess.PIPE if pipe else self._f, stderr=self._f)

    def output(self) -> str:
        return self.log.read_text()[-3000:] if self.log.exists() else ""

    def stop(self, timeout: float = 5.0) -> None:
        import signal

        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, signal.SIGTERM)
                self.p.wait(timeout)
            except ProcessLookupError:
                pass
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait()
        self._f.close()


class Lines:
    """JSON lines of the observer, read in a thread."""

    def __init__(self, proc: Child):
        self.items: list[dict] = []
        self.lock = threading.Lock()
        self._t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._t.start()

    def _read(self, proc: Child) -> None:
        for ln in proc.p.stdout:
            try:
                d = json.loads(ln)
            except ValueError:
                continue
            with self.lock:
                self.items.append(d)

    def since(self, w0: float, kind: str | None = None) -> list[dict]:
        with self.lock:
            return [d for d in self.items if d.get("w", 0) >= w0 and (kind is None or d["k"] == kind)]

    def wait(self, pred, timeout_s: float, from_start: bool = False) -> dict | None:
        """The first item from now on (or from the start) that satisfies ``pred``."""
        deadline = time.monotonic() + timeout_s
        with self.lock:
            n = 0 if from_start else len(self.items)
        while time.monotonic() < deadline:
            with self.lock:
                new = self.items[n:]
                n = len(self.items)
            for d in new:
                if pred(d):
                    return d
            time.sleep(0.05)
        return None


def test_partition_between_two_hosts_falls_back_and_recovers(hosts, tmp_path, default_gp):
    sec = provision(tmp_path / "secrets", hosts=[A_IP, "localhost"], router=f"tls/{A_IP}:{PORT}",
                    listen=f"tls/0.0.0.0:{PORT}")
    d = sec["dir"]
    env = {"SWINGSAFE_LAB_SECRET": sec["lab_secret"], "PYTHONPATH": str(ROOT)}
    common = ["--set", "runtime.heartbeat_hz=10", "--set", "rig.controller=reactive",
              "--set", f"gp.model_path={default_gp['model']}", "--set", f"recorder.dir={tmp_path}",
              "--set", "dashboard.port=18080", "--set", f"dashboard.recordings_dir={tmp_path}"]

    lab = Config()
    control_nice = int(lab["lab.control_nice"])

    def run_in(ns: str, *args: str, log: str, pipe: bool = False, nice: int | None = control_nice) -> Child:
        return Child(["ip", "netns", "exec", ns, sys.executable, *args], env, str(ROOT), tmp_path / f"{log}.log", pipe,
                     nice=nice)

    def service(ns: str, name: str) -> Child:
        nice = control_nice if name in priority.CONTROL else int(lab["lab.background_nice"])
        return run_in(ns, "-m", "services.cli", "service", name, "--config", "deploy/lab-client.toml",
                      "--set", f"bus.config_file={d / f'zenoh-lab-client-{name}.json5'}", *common, log=name, nice=nice)

    procs: list[Child] = []
    try:
        # the services retry the router until it listens
        procs.append(run_in(hosts["A"], "-m", "services.lab.router", "--config", str(d / "zenoh-lab-router.json5"),
                            log="router"))
        for name in ("acquisition", "estimation", "prediction"):
            procs.append(service(hosts["A"], name))
        for name in ("planning", "dashboard"):
            procs.append(service(hosts["B"], name))
        # the observer stands where the rig is (host A, the rig's priority); it needs heartbeats, plans, joints
        obs_p = run_in(hosts["A"], "-m", "tests.lab.observer", "--zenoh-config",
                       str(d / "zenoh-lab-client-recorder.json5"), "--seconds", "600", "--topics", "st,plan,j",
                       log="observer", pipe=True)
        procs.append(obs_p)
        obs = Lines(obs_p)
        names = ("acquisition", "estimation", "prediction", "planning", "dashboard")
        seen: set[str] = set()
        # generous deadlines (polled, so a fast run is not slowed): a loaded 2-core machine starts Python slowly
        assert obs.wait(lambda e: e["k"] == "st" and seen.add(e["s"]) is None and seen >= set(names), 240,
                        from_start=True), (
            f"heartbeats seen only from {seen}")
        # the loop is closed: reactive plans reach the rig, the rig is not in fallback
        ok = obs.wait(lambda e: e["k"] == "plan" and e["ctl"] == "reactive" and e["status"] in ("ok", "soft", "reused"), 120)
        assert ok is not None, "no reactive plan before the cut"
        calm = obs.wait(lambda e: e["k"] == "st" and e["s"] == "acquisition" and e["state"] == "ok", 120)
        assert calm is not None, "the rig never left its fallback before the cut"

        w_cut = time.time()
        _ip("-n", hosts["A"], "link", "set", hosts["va"], "down")
        w_down = time.time()            # the link is down once the command returns
        fb = obs.wait(lambda e: e["k"] == "st" and e["s"] == "acquisition" and e["state"] == "fallback", 60)
        assert fb is not None, "the rig did not fall back when the plans stopped"
        assert "plan" in fb["why"], fb
        time.sleep(4.0)                 # the cut lasts a few seconds
        # what B published after the link went down cannot have reached A (judged by when it was published:
        # a slow observer may still be reading what crossed before the cut)
        during = [e for e in obs.since(0, "plan") if (e.get("pub") or e["w"]) >= w_down + 0.5]
        assert not during, f"plans arrived through a cut link: {during[:2]}"
        assert not [e for e in obs.since(0, "st") if e["s"] in ("planning", "dashboard")
                    and (e.get("pub") or e["w"]) >= w_down + 0.5]

        w_up = time.time()
        _ip("-n", hosts["A"], "link", "set", hosts["va"], "up")
        back = obs.wait(lambda e: e["k"] == "st" and e["s"] == "planning" and e["w"] > w_up, 120)
        assert back is not None, "planning never came back"
        assert obs.wait(lambda e: e["k"] == "st" and e["s"] == "dashboard" and e["w"] > w_up, 120) is not None
        plan_back = obs.wait(lambda e: e["k"] == "plan" and e["w"] > w_up and e["status"] in ("ok", "soft", "reused"), 120)
        assert plan_back is not None, "no reactive plan after the link returned"
        rec = obs.wait(lambda e: e["k"] == "st" and e["s"] == "acquisition" and e["w"] > plan_back["w"]
                       and e["state"] == "ok", 120)
        assert rec is not None, "the rig stayed in fallback after the link returned"
        print(f"partition: fallback {fb['w'] - w_cut:.2f} s after the cut; planning back {back['w'] - w_up:.2f} s, "
              f"first good plan {plan_back['w'] - w_up:.2f} s, rig ok {rec['w'] - w_up:.2f} s after the link returned")
        bad = obs.since(0, "jbad")
        assert not bad, f"NaN or out-of-range joint samples: {bad[:3]}"
        assert all(e["finite"] for e in obs.since(0, "plan")), "a plan with non-finite coefficients"
        assert obs.since(0, "j"), "no joint samples were checked"
        for p in procs[1:-1]:
            assert p.p.poll() is None, f"a service died: {p.output()[-2000:]}"
    finally:
        for p in reversed(procs):
            p.stop()
