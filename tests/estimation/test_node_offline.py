"""EstimationNode in batch (LocalBus), the offline re-estimation and the step-frame RMSE."""
from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from schemas.messages import EstimateLeg, GaitEvent, Imu, Joints, Lidar, Load, SensorBatch, SensorFrame, TruthLeg
from services.common.batcher import Batcher
from services.common.bus import encode
from services.common.config import Config
from services.common.lockstep import LocalBus
from services.estimation import offline
from services.estimation.node import EstimationNode
from services.estimation.synthetic import make_walk

DEG = 180 / math.pi


@pytest.fixture(scope="module")
def walk():
    return make_walk(3, seed=21)


def sensor_messages(w, start=0, stop=None, drop_lidar=(), drop_load=()):
    """The rig's message order per sample: imu, lidar, joints, load (same t)."""
    out = []
    stop = w.t.size if stop is None else stop
    for i in range(start, stop):
        t = float(w.t[i])
        out.append(Imu(t=t, gyro=w.gyro[i].tolist(), accel=w.accel[i].tolist()))
        if i not in drop_lidar:
            out.append(Lidar(t=t, range_m=float(w.lidar[i]), valid=True))
        out.append(Joints(t=t, knee_deg=float(w.knee[i]) * DEG, knee_vel_dps=0.0, ankle_deg=float(w.ankle[i]) * DEG,
                          ankle_vel_dps=0.0))
        if i not in drop_load:
            out.append(Load(t=t, force_n=[0.0, 0.0, float(w.fz[i])]))
    return out


def truth_messages(w, to_world=True):
    out = []
    for i in range(w.t.size):
        shift = np.zeros(3)
        pts = {k: (w.truth[k][i] + shift).tolist() for k in ("hip", "knee", "ankle", "heel", "toe")}
        out.append(TruthLeg(t=float(w.t[i]), phase="stance" if w.stance[i] else "swing", swing=int(w.stance_index[i]),
                            controller="minjerk", thigh_angle_deg=float(w.truth["thigh"][i]) * DEG,
                            hip_height_m=pts["hip"][2], knee_deg=0.0, ankle_deg=0.0, grf_n=[0.0, 0.0, 0.0], **pts))
    return out


def sensor_frames(w, stop=None, invalid_lidar=(), load_n=None):
    """The rig's frame per sample (the live path); ``invalid_lidar``: samples whose LIDAR reads nothing."""
    stop = w.t.size if stop is None else stop
    return [SensorFrame(t=float(w.t[i]), gyro=w.gyro[i].tolist(), accel=w.accel[i].tolist(),
                        range_m=0.0 if i in invalid_lidar else float(w.lidar[i]), lidar_valid=i not in invalid_lidar,
                        knee_deg=float(w.knee[i]) * DEG, knee_vel_dps=0.0, ankle_deg=float(w.ankle[i]) * DEG,
                        ankle_vel_dps=0.0, force_n=[0.0, 0.0, float(w.fz[i]) if load_n is None else load_n])
            for i in range(stop)]


def _run_node(msgs, cfg=None):
    """Frames (in 10-frame batches on the 10 ms grid, as the rig sends them, flushed before each event)
    and events through the node; returns it, the estimates (every batch's samples) and the batches."""
    out = []
    bus = LocalBus(on_message=lambda k, m: out.append((k, m)))
    node = EstimationNode(bus, cfg or Config(), strict=True)
    node.setup()
    frames = Batcher(bus.publisher("sensors/batch"), lambda t, fs: SensorBatch(t=t, frames=fs))
    events = bus.publisher("gait/events")
    for m in msgs:
        if isinstance(m, GaitEvent):
            frames.flush()
            events.put(m)
        else:
            frames.add(m)
        bus.drain()
    frames.flush()
    bus.drain()
    batches = [m for k, m in out if k.endswith("estimate/batch")]
    return node, [e for b in batches for e in b.samples], batches


def test_node_publishes_one_estimate_per_frame_at_sensor_time_in_batches(walk):
    node, est, batches = _run_node(sensor_frames(walk, stop=600, invalid_lidar={100, 101}))
    assert len(est) == 600
    ts = [e.t for e in est]
    assert ts == sorted(ts) and ts[0] == pytest.approx(walk.t[0]) and all(e.sensor_t == e.t for e in est)
    assert not est[100].lidar_used and not est[101].lidar_used and est[102].lidar_used
    # 100 Hz on the rig's 10 ms grid: each batch ends on a grid tick and holds at most 10 samples
    assert all(round(b.t * 1000) % 10 == 0 for b in batches[:-1])        # the last: flushed at the end
    assert all(b.t == b.samples[-1].t and 1 <= len(b.samples) <= 10 for b in batches)
    assert len(batches) == pytest.approx(600 / 10, abs=2)
    c = node.counters()
    assert c["published.estimate/leg"] == 600 and c["published.estimate/batch"] == len(batches)
    assert c["step_us_p50"] > 0 and c["step_us_p99"] >= c["step_us_p50"]
    assert est[-1].phase == ("stance" if walk.stance[599] else "swing") and len(est[-1].cov_diag) == 10
    for e in est[::97]:                       # the wire takes them (no numpy scalars)
        assert msgspec.json.decode(encode(e), type=EstimateLeg) == e
    st = node.status(1000.0, 0.0)
    assert st.state == "ok" and "ekf.lidar_gated" in st.counters


def test_frames_step_like_the_sample_sets_of_contract_v1(walk):
    """A frame is the four v1 messages of its tick: the same estimates either way."""
    from services.estimation.runner import EstimationRunner

    a, b = EstimationRunner(Config()), EstimationRunner(Config())
    via_sets = _estimates_of(a, sensor_messages(walk, stop=300), lambda i: False) + a.flush()
    via_frames = [b.on_frame(f) for f in sensor_frames(walk, stop=300)]
    assert via_frames == via_sets


def test_one_estimate_batch_per_sensor_batch(walk):
    """The estimator mirrors the rig's batches: an event's early flush gives an early estimate batch too."""
    frames = sensor_frames(walk, stop=40)
    ev = GaitEvent(t=frames[24].t, kind="toe_off", swing=1, controller="reactive")
    node, est, batches = _run_node(frames[:25] + [ev] + frames[25:])
    assert [b.t for b in batches][:4] == [frames[0].t, frames[10].t, frames[20].t, frames[24].t]
    assert len(est) == 40


def test_live_tuning_switches_the_lidar_off(walk):
    bus = LocalBus()
    node = EstimationNode(bus, Config(), strict=True)
    node.setup()
    assert node.runner.ekf.params.use_lidar
    node.cfg.set("ekf.use_lidar", False)
    node.on_params({"ekf.use_lidar": False})
    assert not node.runner.ekf.params.use_lidar
    pub = bus.publisher("sensors/batch")
    seen = []
    bus.subscribe("estimate/batch", lambda b: seen.extend(b.samples))
    for f in sensor_frames(walk, stop=50):
        pub.put(SensorBatch(t=f.t, frames=[f]))
        bus.drain()
    assert seen and not any(e.lidar_used for e in seen)


def test_refused_tuning_value_changes_nothing():
    node = EstimationNode(LocalBus(), Config(), strict=True)
    node.setup()
    from services.common.config import ConfigError
    with pytest.raises(ConfigError):
        node.cfg.set("ekf.sigma_lidar_m", -1.0)
    assert node.runner.ekf.params.sigma_lidar == Config()["ekf.sigma_lidar_m"]


def test_reestimate_equals_the_node_and_rmse_in_the_true_step_frame(walk):
    msgs = sensor_messages(walk)
    _, est_node, _ = _run_node(sensor_frames(walk))
    est = offline.reestimate([("sim0", "x", m, 0) for m in msgs], Config())
    assert len(est) == walk.t.size                              # flush() steps the last set
    for a, b in zip(est_node[::50], est[::50]):
        assert a == b
    truth = truth_messages(walk)
    r = offline.heel_toe_rmse_mm(est, truth, [])
    # independent computation: per swing, subtract the true stance toe of the preceding stance
    err = []
    for i in range(walk.t.size):
        if walk.stance[i]:
            continue
        anchor = walk.truth["anchor"][walk.stance_index[i]] * [1, 1, 0]
        for name in ("heel", "toe"):
            err.append(np.sum((np.asarray(getattr(est[i], name)) - (walk.truth[name][i] - anchor)) ** 2))
    assert r == pytest.approx(math.sqrt(np.mean(err)) * 1000, rel=1e-9)
    assert r < 30.0


def test_rmse_is_frame_invariant_and_detects_an_offset(walk):
    """Truth in any world frame (shifted in x, y) gives the same RMSE; an estimate off by 1 cm shows it."""
    est = offline.reestimate(sensor_messages(walk), Config())
    truth = truth_messages(walk)
    shifted = [msgspec.structs.replace(t, **{k: (np.asarray(getattr(t, k)) + [3.0, -1.0, 0.0]).tolist()
                                             for k in ("hip", "knee", "ankle", "heel", "toe")}) for t in truth]
    r0 = offline.heel_toe_rmse_mm(est, truth)
    assert offline.heel_toe_rmse_mm(est, shifted) == pytest.approx(r0, rel=1e-9)
    off = [msgspec.structs.replace(e, heel=(np.asarray(e.heel) + [0, 0, 0.01]).tolist(),
                                   toe=(np.asarray(e.toe) + [0, 0, 0.01]).tolist()) for e in est]
    r1 = offline.heel_toe_rmse_mm(off, truth)
    assert r1 > r0 and r1 <= math.hypot(r0, 10.0) + 2 * r0
    assert offline.heel_toe_rmse_mm(est, [t for t in truth if t.phase == "stance"]) is None


def test_stance_from_gait_events(walk):
    cfg = Config({"ekf.stance_source": "events"})
    # no load: the load cell reads nothing, stance comes from the events
    msgs = [GaitEvent(t=0.0, kind="heel_strike", swing=0, controller="minjerk")] + sensor_frames(walk, 400, load_n=0.0)
    _, est, _ = _run_node(msgs, cfg)
    assert all(e.phase == "stance" for e in est)
    assert est[-1].toe[2] == pytest.approx(0.0, abs=1e-6)        # the stance toe pseudo-measurement ran


# ---------------------------------------------------------------- live behaviour: reordering, backlog, degraded episodes

def _estimates_of(runner, msgs, hold):
    out = []
    for i, m in enumerate(msgs):
        out.extend(runner.on_message(m, hold=hold(i)))
    return out


def test_reordered_input_while_backlogged_is_stepped_complete_and_in_order(walk):
    """Zenoh delivers the four topics on its own threads; behind a backlog their order drifts by far more
    than the 10-set window.  With hold (more input queued) every set waits for its messages: nothing is
    stepped incomplete or dropped, and the estimates equal those of the in-order stream."""
    from services.estimation.runner import EstimationRunner

    msgs = sensor_messages(walk, stop=400)
    ref = _estimates_of(EstimationRunner(Config()), msgs, lambda i: False)
    # every LIDAR and load message 40 sets (160 messages) late
    late = [m for m in msgs if isinstance(m, (Lidar, Load))]
    early = [m for m in msgs if not isinstance(m, (Lidar, Load))]
    shuffled = []
    for i in range(len(early) // 2 + 40):
        shuffled += early[2 * i:2 * i + 2]
        if i >= 40:
            shuffled += late[2 * (i - 40):2 * (i - 40) + 2]
    assert len(shuffled) == len(msgs)
    r = EstimationRunner(Config())
    got = _estimates_of(r, shuffled, lambda i: i < len(shuffled) - 1)    # the queue is empty after the last
    got += r.flush()
    assert [e.t for e in got] == [e.t for e in ref]
    assert got == ref
    c = r.counters()
    assert c["stale_dropped"] == 0 and c["incomplete_sets"] == 0 and c["missing_lidar"] == 0
    assert c["hold_waits"] > 0 and c["pending_sets_max"] > 40
    # without hold (the queue is empty each time) the window forces the sets out incomplete, as before
    r2 = EstimationRunner(Config())
    got2 = _estimates_of(r2, shuffled, lambda i: False) + r2.flush()
    c2 = r2.counters()
    assert c2["stale_dropped"] > 0 and c2["incomplete_sets"] > 0 and len(got2) == len(ref)


def test_hold_is_bounded_by_max_pending(walk):
    """A message that never comes cannot stall the service: past max_pending sets the oldest is stepped."""
    from services.estimation.runner import EstimationRunner

    msgs = [m for m in sensor_messages(walk, stop=300) if not (isinstance(m, Load) and abs(m.t - walk.t[5]) < 1e-9)]
    r = EstimationRunner(Config(), max_pending=50)
    got = _estimates_of(r, msgs, lambda i: True)
    c = r.counters()
    assert c["incomplete_sets"] == 1 and c["pending_sets_max"] == 51
    assert len(got) == 300 - c["pending_sets"]
    assert [e.t for e in got] == sorted(e.t for e in got)


def test_degraded_episodes_are_logged_once_each_and_counted(caplog):
    """A diverging EKF: one warning per episode (not one per changed reason), rate-limited in rig time,
    counters in the status; the state is ok again after the re-initialisation."""
    import logging

    from services.estimation import node as node_mod

    w = make_walk(8, seed=7)
    n = w.t.size
    msgs = []
    bad = set()
    for s0 in (1700, 4300):              # two wildly wrong sensor stretches of 0.2 s, 2.6 s apart
        bad |= set(range(s0, s0 + 200))
    for i in range(n):
        t = float(w.t[i])
        g = w.gyro[i] + ([0.0, 6.0, 0.0] if i in bad else 0.0)
        a = w.accel[i] + ([30.0, 0.0, 0.0] if i in bad else 0.0)
        msgs.append(SensorFrame(t=t, gyro=g.tolist(), accel=a.tolist(), range_m=float(w.lidar[i]), lidar_valid=True,
                                knee_deg=float(w.knee[i]) * DEG, knee_vel_dps=0.0, ankle_deg=float(w.ankle[i]) * DEG,
                                ankle_vel_dps=0.0, force_n=[0.0, 0.0, float(w.fz[i])]))
    states = []
    bus = LocalBus()
    node = EstimationNode(bus, Config(), strict=True)
    node.setup()
    pub = bus.publisher("sensors/batch")
    with caplog.at_level(logging.INFO, logger="swingsafe.estimation"):
        for m in msgs:
            pub.put(SensorBatch(t=m.t, frames=[m]))
            bus.drain()
            states.append(node.state)
    c = node.counters()
    ekf = node.runner.ekf
    assert ekf.counters["divergences"] == c["degraded_episodes"] == 2 and ekf.counters["reinits"] == 2
    warned = [r for r in caplog.records if "degraded" in r.getMessage()]
    # the second episode starts < 10 s of rig time after the first: counted, not logged
    assert len(warned) == 1 and "episode 1" in warned[0].getMessage()
    assert c["degraded_unlogged"] == 1
    assert c["degraded_samples"] == states.count("degraded") > 300
    assert states[-1] == "ok" and node.state_why == ""
    assert node.status(1000.0, 0.0).counters["degraded_episodes"] == 2
    # a later episode, past the rate limit, is logged with the count of the unlogged ones
    node._last_log_t -= node_mod.DEGRADED_LOG_EVERY_S
    ekf._diverge("test")
    with caplog.at_level(logging.INFO, logger="swingsafe.estimation"):
        node._episode(float(w.t[-1]))
    msg = [r.getMessage() for r in caplog.records if "degraded" in r.getMessage()][-1]
    assert "episode 3, 1 more since the last report" in msg and node.state == "degraded"
