"""Fixtures of the lab tests."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from services.lab.child import dies_with_parent
from tests.conftest import free_port


def _wait_log(path, text: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return True
        time.sleep(0.1)
    return False


@pytest.fixture(scope="session")
def default_gp(tmp_path_factory):
    """First start of `swingsafe up` with the prediction service and no model: it trains the
    default user's GP, then starts prediction with it. Returns facts about that run."""
    state = tmp_path_factory.mktemp("gp") / "lab"
    env = dict(os.environ)
    env.pop("SWINGSAFE_LAB_SECRET", None)
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--services", "prediction",
                          "--set", f"lab.router_port={free_port()}", "--set", f"lab.state_dir={state}",
                          "--max-s", "900"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env=env, start_new_session=True,
                         preexec_fn=dies_with_parent(signal.SIGTERM))
    lines, ready_s = [], None
    try:
        deadline = t0 + 600          # generous (about 30 s alone); the loop ends at the line it waits for
        while time.monotonic() < deadline:
            ln = p.stdout.readline()
            if not ln:
                break
            lines.append(ln)
            if "GP model ready" in ln:
                ready_s = time.monotonic() - t0
                break
            if "GP training failed" in ln:
                break
        if ready_s is not None:      # until the prediction service that uses the model is beating
            _wait_log(state / "logs" / "prediction.log", "running on rig", 120)
        p.send_signal(signal.SIGINT)
        p.wait(60)
        lines.extend(p.stdout.readlines())
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return {"model": state / "gp-default.json", "ready_s": ready_s, "output": "".join(lines),
            "prediction_log": (state / "logs" / "prediction.log").read_text()
            if (state / "logs" / "prediction.log").exists() else "", "rc": p.returncode}
