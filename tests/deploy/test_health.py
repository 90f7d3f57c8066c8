"""The compose health check against a real service process."""
from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import Proc

pytestmark = pytest.mark.integration


def test_health_is_ok_for_a_running_service_and_not_for_a_missing_one(router, tmp_path):
    svc = Proc([sys.executable, "-m", "services.cli", "service", "recorder", "--connect", router,
                "--set", f"recorder.dir={tmp_path}"])
    try:
        ok = subprocess.run([sys.executable, "-m", "services.lab.health", "recorder", "--connect", router,
                             "--timeout", "8"], capture_output=True, text=True, timeout=30)
        assert ok.returncode == 0, ok.stderr + svc.output()
        assert ok.stdout.startswith("recorder: ok")
        bad = subprocess.run([sys.executable, "-m", "services.lab.health", "planning", "--connect", router,
                              "--timeout", "1.5"], capture_output=True, text=True, timeout=30)
        assert bad.returncode == 1 and "no heartbeat" in bad.stderr
    finally:
        svc.stop()
