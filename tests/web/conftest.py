"""One synthetic lab per test module: router, synthetic traffic, service shells, minimal recorder, dashboard."""
from __future__ import annotations

import sys
import time

import pytest

from tests.conftest import ROUTER_SCRIPT, Proc, free_port, wait_port
from tests.web import lab as L


@pytest.fixture(scope="module")
def module_router():
    port = free_port()
    proc = Proc([sys.executable, "-c", ROUTER_SCRIPT, f"tcp/127.0.0.1:{port}"])
    wait_port(port)
    yield f"tcp/127.0.0.1:{port}"
    proc.stop()


@pytest.fixture(scope="module")
def synthlab(module_router, tmp_path_factory):
    """Synthetic rig/estimate/forecast/plan traffic (acquisition and planning heartbeats), a real
    ``estimation`` service shell (owns the ekf.* tunables), a ``prediction`` shell to kill, the
    recorder service (services/recorder), and the dashboard process."""
    rec_dir = tmp_path_factory.mktemp("recordings")
    t0 = time.time() - 50.0
    procs = []
    try:
        procs.append(L.start_synth(module_router, t0, services="acquisition,planning"))
        procs.append(L.start_node("tests.web.param_node", module_router, "estimation"))
        rec = Proc([sys.executable, "-m", "services.cli", "service", "recorder", "--connect", module_router,
                    "--set", f"recorder.dir={rec_dir}"], env={"SWINGSAFE_LAB_SECRET": L.SECRET}, cwd=L.ROOT)
        procs.append((rec, L.Reader(rec)))
        dash = L.start_dashboard(module_router, f"dashboard.recordings_dir={rec_dir}")
        procs.append(dash)
        yield {"router": module_router, "t0": t0, "url": dash[2], "dash": dash, "rec_dir": rec_dir, "procs": procs}
    finally:
        out = L.stop_all(*reversed(procs))
        print(out[-6000:])
