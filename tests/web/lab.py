"""Helpers for dashboard tests: the synthetic lab, the dashboard process, headless Chromium."""
from __future__ import annotations

import contextlib
import shutil
import sys
import tempfile
import threading
import time

import zenoh

from schemas.messages import Status
from services.common.bus import Bus, zenoh_config
from tests.conftest import ROOT, Proc, free_port

SECRET = "test-lab-secret-0123456789abcdef"
PASSCODE = "open-sesame-42"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if not exe:
        raise RuntimeError("Debian's chromium is not installed (apt-get install chromium)")
    return exe


class Reader:
    """Collects a child's output lines on a thread (so its pipe never fills)."""

    def __init__(self, proc: Proc):
        self.proc = proc
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        for line in self.proc.p.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for ln in self.lines:
                if text in ln:
                    return ln
            if self.proc.p.poll() is not None:
                break
            time.sleep(0.05)
        raise TimeoutError(f"{text!r} not printed; output:\n" + "\n".join(self.lines[-40:]))

    def text(self) -> str:
        return "\n".join(self.lines)


def start_synth(router: str, t0: float, services: str = "acquisition,estimation,planning", rig: str = "sim0"):
    p = Proc([sys.executable, "-m", "tests.web.synth", router, "--t0", repr(t0), "--services", services,
              "--rig", rig], cwd=ROOT)
    r = Reader(p)
    r.wait_for("ready")
    return p, r


def start_dashboard(router: str, *sets: str, rig: str = "sim0", secret: str | None = SECRET,
                    passcode: str = PASSCODE):
    port = free_port()
    args = [sys.executable, "-m", "services.cli", "service", "dashboard", "--connect", router, "--rig", rig,
            "--set", f"dashboard.port={port}", "--set", f"dashboard.passcode={passcode}"]
    for s in sets:
        args += ["--set", s]
    # a state folder of its own (accounts, lockout, audit, request counter) unless a test names one:
    # never the developer's recordings/.lab, whose accounts would turn the demo passcode off
    env = {"SWINGSAFE_LAB_SECRET": secret or "", "SWINGSAFE_STATE_DIR": tempfile.mkdtemp(prefix="ss-dash-state-")}
    p = Proc(args, env=env, cwd=ROOT)
    r = Reader(p)
    line = r.wait_for("dashboard: serving on", timeout=30)
    url = line.split("serving on", 1)[1].strip()
    return p, r, url


def start_node(module: str, router: str, *extra: str, secret: str = SECRET):
    p = Proc([sys.executable, "-m", module, router, *extra], env={"SWINGSAFE_LAB_SECRET": secret}, cwd=ROOT)
    return p, Reader(p)


@contextlib.contextmanager
def bus(router: str, rig: str = "sim0"):
    with Bus(zenoh.open(zenoh_config("client", connect=router)), rig, "test") as b:
        yield b


def wait_status(router: str, service: str, timeout: float = 15.0, rig: str = "sim0") -> Status:
    got: list[Status] = []
    with bus(router, rig) as b:
        b.subscribe(f"status/{service}", got.append)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not got:
            b.poll(0.05)
    if not got:
        raise TimeoutError(f"no heartbeat from {service}")
    return got[-1]


@contextlib.contextmanager
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


SCENE_JS = """(show) => {
  // viser's 3-D view sits in a div (position relative, z-index 0) watched by an IntersectionObserver:
  // out of view, viser stops drawing it (software WebGL is most of a page's CPU here) and keeps
  // applying every message, so the GUI and the header stay live
  for (const c of document.querySelectorAll('canvas')) {
    let w = c.parentElement;
    for (let i = 0; w && i < 4 && !(w.style.position === 'relative' && w.style.zIndex === '0'); i++) w = w.parentElement;
    if (w && w.style.zIndex === '0') { w.style.display = show ? '' : 'none'; return true; }
  }
  return false;
}"""


def show_scene(page, show: bool = True) -> None:
    """Hide the 3-D view for tests about the GUI (a loaded machine then still answers clicks), and show
    it again for a screenshot."""
    assert page.evaluate(SCENE_JS, show), "no 3-D view found"
    if show:
        page.wait_for_timeout(1500)        # a few frames to draw it again


def open_page(b, url: str, width: int = 1280, height: int = 900, scene: bool = True):
    page = b.new_page(viewport={"width": width, "height": height})
    page.set_default_timeout(180000)  # a software-rendered page on a loaded machine can be very slow
    # the page is one large file: on a machine at load 15 its "load" event has taken over 90 s, so
    # wait for the response only and then for the dashboard itself, with deadlines to match
    page.goto(url, wait_until="commit", timeout=180000)
    # the header is re-rendered at the scene rate, so poll for it rather than wait on one element
    page.wait_for_function("() => !!document.getElementById('ss-est')", timeout=240000, polling=250)
    if not scene:
        page.wait_for_function("() => document.querySelectorAll('canvas').length > 0", timeout=240000, polling=250)
        show_scene(page, False)
    return page


def stop_all(*procs) -> str:
    out = []
    for p in procs:
        if p is None:
            continue
        proc, reader = (p[0], p[1]) if isinstance(p, tuple) else (p, None)
        proc.stop()
        if reader is not None:
            out.append(reader.text()[-3000:])
    return "\n---\n".join(out)
