"""bench_lab --pin-control-core (issue 23): control services on one CPU, the rest on the other (taskset -a)."""
import os
import shutil
import subprocess
import sys

import pytest

from bench.bench_lab import pin


@pytest.mark.skipif(shutil.which("taskset") is None or (os.cpu_count() or 1) < 2, reason="needs taskset, 2 CPUs")
def test_control_services_go_to_one_cpu_and_the_rest_to_the_other():
    procs = {name: subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
             for name in ("planning", "router", "acquisition", "recorder")}
    try:
        done = pin({n: p.pid for n, p in procs.items()})
        assert done == {"planning": 0, "router": 0, "acquisition": 1, "recorder": 1}
        for n, p in procs.items():
            assert os.sched_getaffinity(p.pid) == {done[n]}, n
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
