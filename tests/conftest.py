"""Shared fixtures: free ports, an embedded zenoh router in a subprocess, process helpers."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "tests" / "artifacts"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listening on port {port}")


ROUTER_SCRIPT = """
import sys, time, signal
from services.common.bus import open_router
r = open_router(sys.argv[1])
print("ready", flush=True)
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
try:
    while not stop:
        time.sleep(0.05)
finally:
    r.close()
"""


class Proc:
    """A child process in its own process group, always reaped."""

    def __init__(self, args, env=None, **kw):
        e = dict(os.environ)
        e.update(env or {})
        self.p = subprocess.Popen(args, env=e, start_new_session=True, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, **kw)

    def stop(self, sig=signal.SIGTERM, timeout=5.0) -> int:
        if self.p.poll() is None:
            try:
                os.killpg(self.p.pid, sig)
            except ProcessLookupError:
                pass
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait()
        return self.p.returncode

    def output(self) -> str:
        if self.p.poll() is None:
            return ""
        return self.p.stdout.read() if self.p.stdout else ""


@pytest.fixture
def router():
    """An embedded zenoh router on a free loopback port; yields its endpoint."""
    port = free_port()
    proc = Proc([sys.executable, "-c", ROUTER_SCRIPT, f"tcp/127.0.0.1:{port}"])
    wait_port(port)
    yield f"tcp/127.0.0.1:{port}"
    proc.stop()


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
