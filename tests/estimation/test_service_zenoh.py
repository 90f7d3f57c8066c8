"""`swingsafe service estimation` as a real process over Zenoh: sensor batches in, estimate batches out
(one per batch, every sample), live tuning of ekf.use_lidar, status counters with the step time."""
from __future__ import annotations

import json
import signal
import sys
import time

import pytest
import zenoh

from services.common.auth import SECRET_ENV, make_request, new_secret
from services.common.bus import Bus, zenoh_config
from services.estimation.synthetic import make_walk
from tests.conftest import ROOT, Proc
from schemas.messages import SensorBatch
from tests.estimation.test_node_offline import sensor_frames

RIG = "esttest"


def _wait(bus, cond, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        bus.poll(0.05)
        if cond():
            return True
    return False


def _send(bus, pub, frames):
    """As the rig sends them: 10 frames per batch, a batch per 10 ms."""
    for i in range(0, len(frames), 10):
        pub.put(SensorBatch(t=frames[i:i + 10][-1].t, frames=frames[i:i + 10]))
        bus.poll(0)
        time.sleep(0.01)


@pytest.mark.integration
def test_service_estimates_over_zenoh(router):
    secret = new_secret()
    proc = Proc([sys.executable, "-m", "services.cli", "service", "estimation", "--connect", router, "--rig", RIG],
                env={SECRET_ENV: secret}, cwd=str(ROOT))
    w = make_walk(1, seed=41)
    frames = sensor_frames(w, stop=800)
    got, status, params, batches = [], [], [], []
    try:
        with Bus(zenoh.open(zenoh_config("client", connect=router)), RIG, "test") as bus:
            bus.subscribe("estimate/batch", lambda b: (batches.append(b), got.extend(b.samples)))
            bus.subscribe_raw(bus.key("status/estimation"), lambda _k, p: status.append(json.loads(p)))
            bus.subscribe("params/estimation", params.append)
            assert _wait(bus, lambda: status, 20), proc.output()
            pub = bus.publisher("sensors/batch")
            assert _wait(bus, lambda: pub._pub.matching_status.matching, 5)
            _send(bus, pub, frames[:400])                  # the first 400 samples with the LIDAR on
            # one frame per tick, one batch per message: nothing to assemble, nothing lost
            assert _wait(bus, lambda: len(got) >= 400, 30), (len(got), proc.output())
            # switch the LIDAR off, through the signed parameter path the dashboard uses
            bus.publisher("params/estimation/set").put(make_request("ekf.use_lidar", False, secret.encode(), rig=RIG))
            acked = _wait(bus, lambda: any(p.ack is not None and p.ack.key == "ekf.use_lidar" for p in params), 10)
            n_before = len(got)
            _send(bus, pub, frames[400:])
            assert _wait(bus, lambda: len(got) >= 800, 30), (len(got), proc.output())
            hb = len(status)
            assert _wait(bus, lambda: len(status) > hb + 1, 5)
            c = status[-1]["counters"]
            assert _wait(bus, lambda: status[-1]["counters"]["published.estimate/leg"] >= 800, 10)
    finally:
        rc = proc.stop(signal.SIGTERM, timeout=10)
    assert rc == 0, proc.output()
    ts = [m.t for m in got]
    assert ts == sorted(ts) and len(set(ts)) == len(ts) == 800
    assert len(batches) == 80 and all(b.t == b.samples[-1].t and len(b.samples) == 10 for b in batches)
    assert all(m.sensor_t == m.t for m in got)
    first = [m for m in got if m.t < w.t[400]]
    assert sum(m.lidar_used for m in first) >= 0.7 * len(first)   # some are gated while the filter converges
    ack = [p.ack for p in params if p.ack is not None and p.ack.key == "ekf.use_lidar"]
    assert acked and ack[-1].ok, ack
    assert not any(m.lidar_used for m in got[n_before:] if m.t >= w.t[400])
    c = status[-1]["counters"]
    assert c["published.estimate/leg"] == len(got) and c["published.estimate/batch"] == len(batches)
    assert c["step_us_p50"] > 0 and c["step_us_p99"] >= c["step_us_p50"]
    assert c["ekf.divergences"] == 0 and status[-1]["state"] == "ok"
