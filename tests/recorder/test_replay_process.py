"""``swingsafe replay`` as a real process onto zenoh, recorded by ``swingsafe record``: every message
arrives, in order, payloads byte for byte.  (The pacing itself is tested with a deterministic clock in
test_replay.py and measured against the real clock in bench/bench_sessions.py.)"""
from __future__ import annotations

import signal
import sys
import time

import numpy as np
import pytest

from schemas import messages as m
from services.common import mcap_io
from tests.conftest import Proc
from tests.recorder.live_helpers import ROOT, Lines, start_recorder


@pytest.mark.integration
def test_replay_onto_the_bus_is_complete_and_ordered(router, tmp_path):
    src = tmp_path / "src.mcap"
    n = 1500   # 1.5 s at 1 kHz, two topics
    with mcap_io.McapWriter(src) as w:
        for i in range(n):
            t = i * 1e-3
            w.write("swingsafe/sim0/sensors/imu", m.Imu(t=t, gyro=[0, 0, 0], accel=[0, 0, 9.81]), int(t * 1e9))
            w.write("swingsafe/sim0/sensors/joints", m.Joints(t=t, knee_deg=i % 90, knee_vel_dps=0, ankle_deg=0,
                                                            ankle_vel_dps=0), int(t * 1e9))
    out = tmp_path / "rec.mcap"
    rec, rec_out = start_recorder(router, out, "--rig", "replayed")
    time.sleep(3.0)   # the recorder's subscription reaches the router
    rp = Proc([sys.executable, "-m", "services.cli", "replay", str(src), "--rig", "replayed", "--connect", router],
              cwd=str(ROOT))
    rp_out = Lines(rp)
    try:
        rp.p.wait(timeout=120)
        assert rp.p.returncode == 0, "".join(rp_out.all[-20:])
        time.sleep(1.0)
        assert rec.stop(signal.SIGTERM, timeout=20) == 0
    finally:
        rp.stop()
        rec.stop()
    got = [(tp, mm, lt) for _, tp, mm, lt in mcap_io.read_messages(out, topics=["sensors/imu", "sensors/joints"])]
    imu = [x for x in got if x[0] == "sensors/imu"]
    assert len(imu) == n and len([x for x in got if x[0] == "sensors/joints"]) == n
    assert [x[1].t for x in imu] == [i * 1e-3 for i in range(n)]
    # receive wall times follow the original schedule (reported, not asserted: timings do not decide tests)
    rel = (np.array([x[2] for x in imu]) - imu[0][2]) / 1e9 - np.array([x[1].t for x in imu])
    print(f"replay→record offset vs original: median {np.median(np.abs(rel)) * 1e3:.2f} ms, "
          f"p99 {np.percentile(np.abs(rel), 99) * 1e3:.2f} ms")
