"""PredictionNode in batch (LocalBus): 100 Hz in swing, early-swing and stale notes, sources, no model."""
from __future__ import annotations

import math

import msgspec
import numpy as np

from schemas.resolution import res
import pytest

from schemas.messages import EstimateBatch, GaitEvent, PredictHip, TruthBatch
from services.common.batcher import Batcher
from services.common.bus import encode
from services.common.config import Config
from services.common.lockstep import LocalBus
from services.prediction.node import PredictionNode
from services.prediction.synth import synthetic_swings
from tests.prediction.recording import estimate, truth

T0 = 30.0
STANCE = 0.7


@pytest.fixture
def model_path(gp_model_path):
    return gp_model_path


SWING = synthetic_swings(1, 5, rate_hz=1000)[0]


def _run(cfg, n_ms=300, gap=None, source="estimate", events=True, sensor_lag_s=0.0, nan_at=None, phase=True):
    out = []
    bus = LocalBus(on_message=lambda k, m: out.append((k, m)))
    node = PredictionNode(bus, cfg, strict=True)
    node.setup()
    ev = bus.publisher("gait/events")
    # the poses as the live lab sends them: 10-sample batches on the 10 ms grid
    est = Batcher(bus.publisher("estimate/batch"), lambda t, ss: EstimateBatch(t=t, samples=ss))
    tru = Batcher(bus.publisher("truth/batch"), lambda t, ss: TruthBatch(t=t, samples=ss))
    if events:
        ev.put(GaitEvent(t=T0 - STANCE, kind="heel_strike", swing=0, controller="reactive"))
    # a little stance first (the phase-only mode needs to see the change)
    for i in range(5):
        t = T0 - 0.005 + i / 1000
        (est if source == "estimate" else tru).add(
            estimate(t, -0.1, 0.9, "stance") if source == "estimate" else truth(t, -0.1, 0.9, "stance"))
    est.flush()
    tru.flush()
    bus.drain()
    if events:
        ev.put(GaitEvent(t=T0, kind="toe_off", swing=1, controller="reactive"))
    st, a, h = SWING
    for i in range(n_ms):
        t = T0 + st[i]
        if gap is not None and gap[0] <= st[i] < gap[1]:
            continue
        aa = math.nan if nan_at is not None and i == nan_at else a[i]
        if source == "estimate":
            m = estimate(t, aa, h[i], "swing" if phase else "stance")
            m.sensor_t = t - sensor_lag_s
            est.add(m)
        else:
            tru.add(truth(t, aa, h[i], "swing"))
        bus.drain()
    est.flush()
    tru.flush()
    bus.drain()
    return node, [m for k, m in out if k.endswith("predict/hip")]


def _cfg(model_path, **kw):
    cfg = Config()
    cfg.set("gp.model_path", model_path)
    for k, v in kw.items():
        cfg.set(k.replace("__", "."), v)
    return cfg


def test_publishes_at_100hz_with_planner_horizon(model_path):
    node, fc = _run(_cfg(model_path))
    assert node.state == "ok"
    assert 29 <= len(fc) <= 31
    np.testing.assert_allclose(np.diff([m.t for m in fc]), 0.010, atol=1.5e-3)
    assert fc[0].n_conditioning == 1 and "1 of 10" in fc[0].note
    assert [m.n_conditioning for m in fc[:12]] == list(range(1, 11)) + [10, 10]
    last = fc[-1]
    assert last.note == "" and not last.stale and last.swing == 1
    assert len(last.horizon_s) == 20 and last.horizon_s[-1] == pytest.approx(0.6 * STANCE)
    assert last.horizon_s[0] > last.swing_time
    assert last.cond_time_s[-1] == pytest.approx(last.swing_time)
    np.testing.assert_allclose(np.diff(last.cond_time_s), 0.01, atol=1.5e-3)
    st, a, _ = SWING
    # published at the table's resolution (schemas/resolution.py): half a step of the angle, plus the
    # angle's change over half a step of the (rounded) time at a thigh rate below 400 °/s
    tol = 0.5 * res("est_angle").step + 0.5 * res("time").step * 400.0
    np.testing.assert_allclose(last.cond_thigh_angle_deg, np.degrees(np.interp(last.cond_time_s, st, a)), atol=tol)
    for m in fc:
        arrs = [m.thigh_angle_deg, m.thigh_angle_std, m.hip_height_m, m.hip_height_std]
        assert all(len(x) == len(m.horizon_s) and np.all(np.isfinite(x)) for x in arrs)
    assert node.counters()["published"] == len(fc)
    for m in fc:   # LocalBus does not encode: make sure the wire would take them (no numpy scalars)
        assert msgspec.json.decode(encode(m), type=PredictHip) == m


def test_forecast_follows_the_measured_trajectory(model_path):
    _, fc = _run(_cfg(model_path))
    st, a, h = SWING
    m = fc[20]          # 200 ms in, 10 samples
    truth_100 = np.interp(m.swing_time + 0.1, st, a)
    pred_100 = np.interp(m.swing_time + 0.1, m.horizon_s, m.thigh_angle_deg)
    assert abs(pred_100 - math.degrees(truth_100)) < 4.0     # a few degrees, not tens


def test_pose_gap_marks_stale_until_the_window_is_clean(model_path):
    _, fc = _run(_cfg(model_path), gap=(0.150, 0.190))
    after = [m for m in fc if m.swing_time >= 0.19]
    assert after[0].stale and "pose gap" in after[0].note
    assert all(m.stale and "gap" in m.note for m in after[:9])
    assert not after[10].stale
    assert not any(m.stale for m in fc if m.swing_time < 0.15)


def test_old_sensor_data_is_stale(model_path):
    _, fc = _run(_cfg(model_path), sensor_lag_s=0.05, n_ms=60)
    assert fc and all(m.stale and "sensor data 50 ms old" in m.note for m in fc)


def test_truth_stands_in_only_without_estimate(model_path):
    node, fc = _run(_cfg(model_path), source="truth")
    assert fc and all("truth/leg stands in" in m.note for m in fc)
    assert node.counters()["truth_poses_used"] > 200
    node, fc = _run(_cfg(model_path, gp__pose_source="estimate"), source="truth")
    assert fc == []


def test_phase_marks_the_swing_without_gait_events(model_path):
    _, fc = _run(_cfg(model_path), events=False)
    assert 29 <= len(fc) <= 31 and fc[0].swing_time < 0.011
    # no previous stance measured: the planner's default swing duration
    assert fc[-1].horizon_s[-1] == pytest.approx(Config()["minjerk.default_swing_s"])


def test_nothing_outside_swing_and_nan_pose_ignored(model_path):
    _, fc = _run(_cfg(model_path), phase=False, events=False)
    assert fc == []
    node, fc = _run(_cfg(model_path), nan_at=55, n_ms=100)
    assert node.state == "ok" and len(fc) == 10 and all(np.isfinite(m.thigh_angle_deg).all() for m in fc)


def test_live_tuning_changes_the_horizon(model_path):
    cfg = _cfg(model_path)
    bus = LocalBus()
    node = PredictionNode(bus, cfg, strict=True)
    node.setup()
    node.cfg.set("gp.horizon_samples", 7)
    node.on_params({"gp.horizon_samples": 7})
    assert node.sched.p.horizon_samples == 7
    # the measurement-noise floor from the configuration reaches the predictor, and live tuning moves it
    assert node.sched.pred.height.rq.white_variance >= (Config()["gp.min_white_std_mm"] / 1e3) ** 2 - 1e-15
    node.cfg.set("gp.min_white_std_mm", 9.0)
    node.on_params({"gp.min_white_std_mm": 9.0})
    assert node.sched.pred.height.rq.white_variance == pytest.approx(0.009 ** 2)


def test_no_model_degrades_and_publishes_nothing(tmp_path):
    node, fc = _run(Config(), n_ms=50)
    assert fc == [] and node.state == "degraded" and "no GP model" in node.state_why
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    node, fc = _run(_cfg(str(bad)), n_ms=50)
    assert fc == [] and node.state == "error" and "not a SwingSafe hip GP model" in node.state_why
