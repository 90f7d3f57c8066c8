"""Shared fixtures: free ports, an embedded zenoh router in a subprocess, process helpers.

The run checks itself: every process a test starts carries ``SWINGSAFE_TEST_RUN=<id>`` in its
environment (set here at the start of the session, inherited), and one still running when the
session ends (after a grace of ``LEAK_GRACE_S``) fails the run, named with its command line,
and is killed so that it does not load the machine for whatever runs next.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.lab.child import dies_with_parent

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
        # SIGKILL with the test process: a helper blocked in zenoh.open would only note a SIGTERM
        kw.setdefault("preexec_fn", dies_with_parent(signal.SIGKILL))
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


# ---------------------------------------------------------------- nothing written outside the test's own folders
CHECKOUT_STATE = ROOT / "recordings" / ".lab"        # the developer's own lab (auth.DEFAULT_STATE_DIR)


def _tree(folder: Path) -> dict[str, int]:
    if not folder.exists():
        return {}
    return {str(f.relative_to(folder)): f.stat().st_mtime_ns for f in folder.rglob("*") if f.is_file()}


# module- and session-scoped fixtures start before any test's own folder exists: they get the run's
import shutil  # noqa: E402
import tempfile  # noqa: E402
RUN_STATE = tempfile.mkdtemp(prefix="swingsafe-test-state-")
os.environ["SWINGSAFE_STATE_DIR"] = RUN_STATE


@pytest.fixture(autouse=True)
def own_state_dir(tmp_path_factory, monkeypatch):
    """Every test, and every process it starts (they inherit the environment), keeps its lab state —
    audit log, request counters, accounts — in a folder of its own, never in the checkout's."""
    monkeypatch.setenv("SWINGSAFE_STATE_DIR", str(tmp_path_factory.mktemp("lab-state")))


@pytest.fixture(scope="session", autouse=True)
def checkout_state_untouched():
    before = _tree(CHECKOUT_STATE)
    yield
    shutil.rmtree(RUN_STATE, ignore_errors=True)
    after = _tree(CHECKOUT_STATE)
    changed = sorted(k for k in after if before.get(k) != after[k])
    if changed:
        pytest.fail(f"the tests wrote into the checkout's {CHECKOUT_STATE}: {', '.join(changed[:10])} "
                    "(give the service or lab a state folder of its own)", pytrace=False)


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


# ---------------------------------------------------------------- nothing a test starts outlives the run
RUN_ENV = "SWINGSAFE_TEST_RUN"
LEAK_GRACE_S = 5.0
RUN_ID = f"{os.getpid()}-{time.time_ns()}"
# at import, before any test: a nested pytest (a test of this hook) marks its own run, not its parent's
os.environ[RUN_ENV] = RUN_ID


def _ours(pid: int, marker: bytes) -> bool:
    try:
        with open(f"/proc/{pid}/environ", "rb") as f:
            return marker in f.read().split(b"\0")
    except OSError:
        return False


def started_by_this_run() -> dict[int, str]:
    """pid → command line of every live process (not this one) marked with this run's id, or below us."""
    from services.lab.supervisor import _proc_stats, descendants

    marker = f"{RUN_ENV}={RUN_ID}".encode()
    zombies = {pid for pid, fields in _proc_stats() if fields[0] in "ZX"}
    mine = set(descendants(os.getpid()))
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == os.getpid() or int(d) in zombies:
            continue
        pid = int(d)
        if pid in mine or _ours(pid, marker):
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                continue
            if "multiprocessing.resource_tracker" not in cmd:   # Python's own: ends with us (a watched pipe)
                out[pid] = cmd[:200]
    return out


@pytest.fixture(scope="session", autouse=True)
def no_process_outlives_the_run():
    """Set up first, so torn down last: after every other fixture has stopped what it started."""
    yield
    deadline = time.monotonic() + LEAK_GRACE_S
    left = started_by_this_run()
    while left and time.monotonic() < deadline:
        time.sleep(0.1)
        left = started_by_this_run()
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    if left:
        pytest.fail(f"{len(left)} process(es) started by the tests outlived them (killed now):\n"
                    + "\n".join(f"  pid {p}: {c}" for p, c in sorted(left.items())), pytrace=False)


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """The numba kernels, compiled once for the whole run (``make venv`` normally has: then they only load),
    before any test or service process needs them (services/common/jit.py).  Not in an environment without
    numba (the leg's .venv-osl runs only the acquisition source's tests)."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        return
    from services.common.jit import warm

    warm()


# The leg's tests need opensourceleg (numpy < 2), which the main environment does not have: they run
# in .venv-osl, started by tests/acquisition/test_osl_env.py (which fails when it is missing).
import importlib.util as _ilu  # noqa: E402

collect_ignore = [] if _ilu.find_spec("opensourceleg") else ["acquisition/osl_env"]
