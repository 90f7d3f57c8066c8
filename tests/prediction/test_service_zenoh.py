"""`swingsafe service prediction` as a real process over Zenoh: poses in, predict/hip out."""
from __future__ import annotations

import json
import math
import signal
import sys
import time

import numpy as np
import pytest
import zenoh

from schemas.messages import EstimateBatch, GaitEvent
from services.common.batcher import Batcher
from services.common.bus import Bus, zenoh_config
from services.prediction.synth import synthetic_swings
from tests.conftest import ROOT, Proc
from tests.prediction.recording import estimate

RIG = "predtest"


def _service(router, *sets):
    args = [sys.executable, "-m", "services.cli", "service", "prediction", "--connect", router, "--rig", RIG]
    for s in sets:
        args += ["--set", s]
    return Proc(args, cwd=str(ROOT))


def _status_into(bus, out):
    # raw JSON: a heartbeat's rig time t is NaN (null on the wire) until the first input arrives
    bus.subscribe_raw(bus.key("status/prediction"), lambda _k, payload: out.append(json.loads(payload)))


def _wait(bus, cond, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        bus.poll(0.05)
        if cond():
            return True
    return False


@pytest.mark.integration
def test_service_forecasts_over_zenoh(router, gp_model_path):
    proc = _service(router, f"gp.model_path={gp_model_path}")
    got, status = [], []
    try:
        with Bus(zenoh.open(zenoh_config("client", connect=router)), RIG, "test") as bus:
            bus.subscribe("predict/hip", got.append)
            _status_into(bus, status)
            assert _wait(bus, lambda: status, 20), proc.output()
            assert status[-1]["state"] == "ok", status[-1]
            ev = bus.publisher("gait/events")
            est_pub = bus.publisher("estimate/batch")
            est = Batcher(est_pub, lambda t, ss: EstimateBatch(t=t, samples=ss))
            assert _wait(bus, lambda: est_pub._pub.matching_status.matching, 5)
            assert _wait(bus, lambda: ev._pub.matching_status.matching, 5)
            t0 = 100.0
            ev.put(GaitEvent(t=t0 - 0.7, kind="heel_strike", swing=4, controller="reactive"))
            ev.put(GaitEvent(t=t0, kind="toe_off", swing=5, controller="reactive"))
            # events and poses travel on different publishers, which zenoh does not order
            # between each other: let the toe-off land before the swing's poses
            _wait(bus, lambda: False, 0.5)
            st, a, h = synthetic_swings(1, 8, rate_hz=1000)[0]
            for i in range(300):
                if 0.150 <= st[i] < 0.190:
                    continue                       # a 40 ms pose gap
                if est.add(estimate(t0 + st[i], a[i], h[i])):
                    bus.poll(0)
                    time.sleep(0.01)               # a batch per 10 ms, as the estimator sends them
            est.flush()
            assert _wait(bus, lambda: len(got) >= 26, 30), (len(got), proc.output())  # generous: a loaded machine
            hb = len(status)
            assert _wait(bus, lambda: len(status) > hb + 1, 5)
            counters = status[-1]["counters"]
    finally:
        rc = proc.stop(signal.SIGTERM, timeout=10)
    assert rc == 0, proc.output()
    assert all(m.swing == 5 for m in got)
    assert got[0].n_conditioning == 1 and "1 of 10" in got[0].note
    assert max(m.n_conditioning for m in got) == 10
    assert any(m.stale and "pose gap" in m.note for m in got)
    assert not any(m.stale for m in got if m.swing_time < 0.15)
    for m in got:
        assert len(m.horizon_s) == 20 and m.horizon_s[-1] == pytest.approx(0.42)
        assert np.all(np.isfinite(m.thigh_angle_deg)) and np.all(np.isfinite(m.hip_height_std))
    assert counters["published"] == len(got)
    assert counters["forecast_p50_us"] > 0 and math.isfinite(counters["forecast_p99_us"])


@pytest.mark.integration
def test_service_without_model_says_so(router):
    proc = _service(router)
    status = []
    try:
        with Bus(zenoh.open(zenoh_config("client", connect=router)), RIG, "test") as bus:
            _status_into(bus, status)
            assert _wait(bus, lambda: status, 20), proc.output()
    finally:
        rc = proc.stop(signal.SIGTERM, timeout=10)
    assert rc == 0
    assert status[-1]["state"] == "degraded" and "no GP model" in status[-1]["last_error"]
