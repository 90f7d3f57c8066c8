"""The browser helpers (tests/web/lab.py, bench_web's pages) leave no Chromium behind when the
process that drives them is killed: playwright's driver watches its pipe to that process, and
Chromium its pipe to the driver."""
from __future__ import annotations

import shutil
import signal
import subprocess
import sys

import pytest

from services.lab.child import dies_with_parent
from services.lab.supervisor import descendants
from tests.conftest import ROOT
from tests.lab.test_lifecycle import _left

pytestmark = pytest.mark.browser

DRIVER = """
import time
from tests.web.lab import browser
with browser() as b:
    page = b.new_page()
    page.goto("about:blank")
    print("ready", flush=True)
    time.sleep(600)
"""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=lambda s: s.name)
def test_a_killed_browser_driver_leaves_no_chromium(sig):
    if not (shutil.which("chromium") or shutil.which("chromium-browser")):
        pytest.skip("Debian's chromium is not installed")
    p = subprocess.Popen([sys.executable, "-c", DRIVER], stdout=subprocess.PIPE, text=True, cwd=str(ROOT),
                         start_new_session=True, preexec_fn=dies_with_parent(signal.SIGKILL))
    try:
        assert p.stdout.readline().strip() == "ready", p.wait(60)
        pids = [p.pid, *descendants(p.pid)]
        assert len(pids) >= 3, "playwright's driver and Chromium run below the driving process"
        p.send_signal(sig)
        left = _left(pids, what=f"browser driver, {sig.name}")
        assert not left, f"{sig.name} of the driving process left {left}"
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()
