"""OSLSource on the SDK's offline devices (the leg's environment: opensourceleg 3.5, numpy < 2).

Run by tests/acquisition/test_osl_env.py with .venv-osl (`make venv-osl`).  The devices are the
SDK's own classes with ``offline=True``, fed a recorded session's sensor values through the OSL
source's unit conversion inverted; the commands are what the SDK actuators received."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from schemas.messages import PlanTrajectory, Spline
from services.acquisition.osl.feed import write_feed
from services.acquisition.osl.source import OSLSource
from services.acquisition.osl.units import Readings
from services.common import mcap_io
from services.common.config import Config
from services.common.safety import limits_from_config

ROOT = Path(__file__).resolve().parents[3]
SAMPLE = ROOT / "recordings" / "samples" / "walking_10s.mcap"
SAFE_S = 0.020          # every fault ends in its safe state within 20 ms (issue 24)


@pytest.fixture(scope="module")
def feed(tmp_path_factory):
    p = tmp_path_factory.mktemp("feed") / "walk.npz"
    cfg = Config()
    write_feed(SAMPLE, p, leg_cfg(cfg, ""), seconds=4.0)
    return p


def leg_cfg(cfg: Config, feed) -> Config:
    cfg.set("osl.offline", True)
    cfg.set("osl.offline_feed", str(feed))
    cfg.set("acquisition.source", "osl")
    cfg.set("rig.controller", "reactive")
    cfg.set("osl.knee_encoder_sign", -1.0)          # a mirrored encoder: the conversion must undo it
    cfg.set("osl.knee_encoder_zero_deg", 17.0)
    cfg.set("osl.ankle_encoder_zero_deg", -4.0)
    cfg.set("osl.homing_s", 0.3)
    return cfg


def source(feed, **sets) -> OSLSource:
    cfg = leg_cfg(Config(), feed)
    for k, v in sets.items():
        cfg.set(k.replace("__", "."), v)
    s = OSLSource(cfg)
    s.start()
    return s


def step(s: OSLSource, n: int, lab: bool = True, before=None):
    """n ticks with the lab answering every 10 ms (an estimate batch), as the live lab does."""
    out = []
    for _ in range(n):
        if before is not None:
            before(s)
        tk = s.read()
        if tk is None:
            break
        if lab and s.step_index % 10 == 0:
            s.on_estimate(tk.t)
        out.append(tk)
    return out


def recorded_frames(n):
    return [m for _, name, m, _ in mcap_io.read_messages([SAMPLE], topics=["sensors/frame"])][:n]


def sdk_commands(s: OSLSource, joint: str, method: str):
    return [c for c in s.devices.actuators[joint].sent if c.method == method]


def test_devices_are_the_sdks_offline_classes(feed):
    from opensourceleg.actuators.dephy import DephyActuator
    from opensourceleg.common.offline import OfflineMixin
    from opensourceleg.sensors.encoder import AS5048B
    from opensourceleg.sensors.loadcell import DephyLoadcellAmplifier

    s = source(feed)
    d = s.devices
    assert all(isinstance(a, DephyActuator) and a.is_offline for a in d.actuators.values())
    assert all(isinstance(e, AS5048B) and e.is_offline for e in d.encoders.values())
    assert isinstance(d.loadcell, DephyLoadcellAmplifier) and isinstance(d.imu, OfflineMixin) and d.imu.is_offline
    s.stop()


def test_frames_are_the_recorded_frames_through_the_sdk(feed):
    s = source(feed)
    ticks = step(s, 2000)
    rec = recorded_frames(2000)
    assert len(ticks) == 2000
    for tk, f in zip(ticks, rec):
        g = tk.frames[0]
        assert g.t == pytest.approx(f.t, abs=1e-9)
        assert g.knee_deg == pytest.approx(f.knee_deg, abs=1e-9) and g.ankle_deg == pytest.approx(f.ankle_deg, abs=1e-9)
        assert g.accel == pytest.approx(f.accel) and g.gyro == pytest.approx(f.gyro)
        assert g.force_n == pytest.approx(f.force_n)
        assert g.lidar_valid == f.lidar_valid and g.range_m == pytest.approx(f.range_m)
    # velocities: the differentiated encoders, as the rig's (same cutoff), so close to the recorded ones
    kv = [tk.frames[0].knee_vel_dps for tk in ticks[100:]]
    rv = [f.knee_vel_dps for f in rec[100:]]
    err = max(abs(a - b) for a, b in zip(kv, rv))
    assert err < 0.05 * max(abs(x) for x in rv)
    s.stop()


def test_commands_reach_the_sdk_in_impedance_mode_within_limits(feed):
    s = source(feed)
    ticks = step(s, 3000)
    kl, al = limits_from_config(s.cfg)
    for joint, lim, cal in (("knee", kl, s.units.knee), ("ankle", al, s.units.ankle)):
        pos = sdk_commands(s, joint, "set_output_position")
        imp = sdk_commands(s, joint, "set_output_impedance")
        assert len(pos) == len(imp) == len(ticks)                  # one command a tick, each joint
        assert all(c.mode == "IMPEDANCE" for c in pos)
        for c, sent in zip(pos, s.sent):
            out_rad = c.args[0]
            assert math.isfinite(out_rad)
            joint_rad = cal.sign * out_rad                          # the actuator's sense back to the joint's
            assert lim.lo - 1e-9 <= joint_rad <= lim.hi + 1e-9
        k = [c.kwargs["k"] for c in imp]
        assert all(0 <= x <= 1000 for x in k)
    assert s.safety.mode == "walking" and s.phase.swing_index >= 2
    # homing aligned each actuator's zero to its joint encoder: output position = the joint's angle
    a = s.devices.actuators["knee"]
    assert a.output_position == pytest.approx(s.units.knee.sign * math.radians(ticks[-1].frames[0].knee_deg), abs=1e-6)
    s.stop()


def test_homing_ramps_from_the_measured_pose_at_the_safe_impedance(feed):
    s = source(feed)
    ticks = step(s, 400)
    first = s.sent[0]
    assert first.mode == "homing"
    assert first.knee_deg == pytest.approx(ticks[0].frames[0].knee_deg, abs=0.5)   # starts where the leg is
    assert first.knee_k == pytest.approx(s.cfg["osl.safe_stiffness_nm_per_rad"], rel=0.02)
    assert [e.state for e in s.safety_events] == ["walking"]
    assert s.safety_events[0].t == pytest.approx(0.3, abs=0.0015)
    s.stop()


def _walk_to_swing(s):
    step(s, 400)
    while s.phase.phase != "swing":
        step(s, 1)


def _assert_safe(s, ev, since_t, mode, fault):
    assert (ev.state, ev.fault) == (mode, fault)
    assert ev.safe_t - since_t <= SAFE_S + 1e-9
    sent = [c for c in s.sent if c.t >= ev.safe_t]
    assert sent and all(c.mode == mode for c in sent)
    k = s.cfg["osl.safe_stiffness_nm_per_rad"]
    assert all(c.knee_k == k and c.ankle_k == k for c in sent)
    assert all(math.isfinite(c.knee_deg) and math.isfinite(c.ankle_deg) for c in sent)
    pos = sdk_commands(s, "knee", "set_output_position")[-len(sent):]
    assert all(math.isfinite(c.args[0]) for c in pos)            # a NaN never reaches an actuator


def test_fault_nan_sensor(feed):
    s = source(feed)
    _walk_to_swing(s)
    t0 = s.t + 0.001
    n0 = len(s.safety_events)

    orig = s.feed.next
    s.feed.next = lambda: None if s.feed.i >= len(s.feed) else _poisoned(orig)
    step(s, 30)
    ev = s.safety_events[n0]
    _assert_safe(s, ev, t0, "hold", "nan_sensor")
    # the frames stay finite (the actuators' own angle stands in) and say nothing is wrong with the LIDAR
    assert s.counts["encoder_nan"] >= 1
    s.stop()


def _poisoned(nxt):
    r = nxt()
    if r is not None:
        r.knee_enc_rad = math.nan
    return r


def test_fault_frozen_encoder(feed):
    s = source(feed)
    _walk_to_swing(s)
    t0 = s.t + 0.001
    n0 = len(s.safety_events)
    frozen = s.feed.rows[s.feed.i][0]
    orig = s.feed.next

    def stuck():
        r = orig()
        if r is not None:
            r.knee_enc_rad = frozen          # the encoder stops; the motor (and the knee) go on swinging
        return r
    s.feed.next = stuck
    step(s, 40)
    _assert_safe(s, s.safety_events[n0], t0, "hold", "frozen_encoder")
    s.stop()


def test_fault_lidar_dropout_is_lidar_valid_false(feed):
    s = source(feed)
    step(s, 400)
    orig = s.feed.next
    vals = iter([None, math.nan, 0.001, 99.0, math.inf])

    def drop():
        r = orig()
        r.range_raw_m = next(vals)
        return r
    s.feed.next = drop
    ticks = step(s, 5)
    assert all(tk.frames[0].lidar_valid is False and tk.frames[0].range_m == 0.0 for tk in ticks)
    assert s.safety.mode == "walking"                       # a dropout is no fault: the EKF skips the update
    s.stop()


def test_fault_lost_router(feed):
    s = source(feed)
    step(s, 400)
    last = s.t
    step(s, 200, lab=False)
    ev = [e for e in s.safety_events if e.state == "passive"][0]
    assert ev.fault == "lost_lab"
    assert ev.detected_t == pytest.approx(last + s.cfg["osl.lab_timeout_ms"] / 1e3, abs=1e-6)
    _assert_safe(s, ev, ev.detected_t, "passive", "lost_lab")
    step(s, 1500)                                         # the lab is back: walking again, in a stance
    assert s.safety.mode == "walking" and s.safety_events[-1].detail == "the lab is back"
    s.stop()


def _plan(s, knee_deg, ankle_deg, t_end=0.6):
    sp = lambda v: Spline(knots_s=[0.0, t_end], coeffs=[[v, 0.0, 0.0, 0.0, 0.0, 0.0]])
    return PlanTrajectory(t=s.t, swing=s.phase.swing_index, controller="reactive", status="ok",
                          knee=sp(knee_deg), ankle=sp(ankle_deg), solve_ms=1.0, swing_time=0.0)


def test_fault_plan_beyond_the_limits(feed):
    s = source(feed)
    _walk_to_swing(s)
    n0 = len(s.sent)

    def hostile(src):
        if src.phase.phase == "swing":
            assert src.on_plan(_plan(src, 1e4, -1e4)) == ""
    ticks = step(s, 40, before=hostile)
    kl, al = limits_from_config(s.cfg)
    sent = list(s.sent)[n0:]
    assert sent and all(c.mode == "walking" for c in sent)
    assert all(math.degrees(kl.lo) - 1e-6 <= c.knee_deg <= math.degrees(kl.hi) + 1e-6 for c in sent)
    assert all(math.degrees(al.lo) - 1e-6 <= c.ankle_deg <= math.degrees(al.hi) + 1e-6 for c in sent)
    assert s.limiter.n_clamped > 0
    # the torque the impedance can ask for stays within the TOML's limit: |k (θ* − θ)| ≤ τ_max
    for c, tk in zip(sent, ticks):
        f = tk.frames[0]
        assert abs(c.knee_k * math.radians(c.knee_deg - f.knee_deg)) <= s.cfg["osl.knee_torque_limit_nm"] + 1e-6
        assert abs(c.ankle_k * math.radians(c.ankle_deg - f.ankle_deg)) <= s.cfg["osl.ankle_torque_limit_nm"] + 1e-6
    assert s.counts["torque_clamped"] > 0
    # a NaN plan is refused (counted), the command stays finite
    assert s.phase.phase == "swing"
    assert "bad plan" in s.on_plan(_plan(s, math.nan, 0.0)) and s.arbiter.n_bad_plans == 1
    step(s, 5)
    assert all(math.isfinite(c.knee_deg) for c in list(s.sent)[-5:])
    s.stop()


def test_estop_from_the_leg_and_reset(feed):
    s = source(feed)
    step(s, 500)
    t0 = s.t + 0.001
    s.estop("leg computer: SIGUSR1")
    step(s, 30)
    ev = s.safety_events[-1]
    _assert_safe(s, ev, t0, "estop", "leg computer: SIGUSR1")
    assert ev.safe_t == pytest.approx(t0, abs=1e-9)        # on the very next tick
    s.reset()
    step(s, 10)
    assert s.safety.mode == "homing" and s.sent[-1].mode == "homing"
    step(s, 400)
    assert s.safety.mode == "walking"
    s.stop()


def test_over_current_holds(feed):
    s = source(feed)
    step(s, 400)
    orig = s.feed.next
    t0 = s.t + 0.001

    def hot():
        r = orig()
        r.ankle_current_ma = 40_000.0
        return r
    s.feed.next = hot
    step(s, 5)
    _assert_safe(s, s.safety_events[-1], t0, "hold", "over_current")
    s.stop()


def test_no_estimate_runs_the_minimum_jerk_swing(feed):
    s = source(feed)
    _walk_to_swing(s)

    def plan(src):
        if src.phase.phase == "swing":
            src.on_plan(_plan(src, 30.0, 0.0))
    # plans keep coming, estimates do not: the swing falls back to the arbiter's own minimum jerk
    for _ in range(60):
        plan(s)
        s.read()
        s.lab_heard()
    assert s.counts["estimate_fallbacks"] >= 1 and s.arbiter.state == "fallback"
    assert s.safety.mode == "walking"
    s.stop()


def test_bad_configuration_is_one_clear_error(feed, tmp_path):
    from services.common.errors import UserError

    with pytest.raises(UserError, match="osl.offline_feed"):
        source(tmp_path / "missing.npz")
    from services.common.config import ConfigError

    with pytest.raises(ConfigError, match="osl.loadcell_matrix"):
        source(feed, osl__loadcell_matrix=[1.0] * 35)


def test_the_acquisition_node_with_the_osl_source(feed):
    """The service shell: frames in batches, the leg's events, safety/leg on each change, the lab's
    messages feeding the watchdog, osl.estop from the dashboard's parameter path."""
    from schemas.messages import EstimateBatch, Status
    from services.acquisition.node import AcquisitionNode
    from services.common.lockstep import LocalBus

    got = []
    bus = LocalBus(on_message=lambda k, m: got.append((k.split("/", 2)[2], m)))
    cfg = leg_cfg(Config(), feed)
    node = AcquisitionNode(bus, cfg)
    node.setup()
    est = bus.publisher("estimate/batch")
    hb = bus.publisher("status/planning")
    for i in range(600):
        node.tick()
        if i % 10 == 9:
            est.put(EstimateBatch(t=node.osl.t, samples=[]))
            hb.put(Status(service="planning", t=node.osl.t, wall_time=0.0, rate_hz=100.0, lateness_ms=0.0, drops=0))
        bus.drain()
    names = [n for n, _ in got]
    assert names.count("sensors/batch") >= 59
    assert [m.state for n, m in got if n == "safety/leg"] == ["walking"]
    assert node.state == "ok" or node.state == "fallback"
    node.cfg.set("osl.estop", True)
    node.on_params({"osl.estop": True})
    node.tick()
    bus.drain()
    ev = [m for n, m in got if n == "safety/leg"][-1]
    assert (ev.state, ev.fault) == ("estop", "dashboard: osl.estop")
    assert node.state == "fallback" and "estop" in node.state_why
    c = node.counters()
    assert c["safety.estops"] == 1 and c["published.safety/leg"] == 2
    node.close()


def test_sigusr1_on_the_legs_computer_is_an_emergency_stop(feed):
    import os
    import signal

    from services.acquisition.node import AcquisitionNode
    from services.common.lockstep import LocalBus

    got = []
    bus = LocalBus(on_message=lambda k, m: got.append((k.split("/", 2)[2], m)))
    old = signal.getsignal(signal.SIGUSR1)
    try:
        node = AcquisitionNode(bus, leg_cfg(Config(), feed))
        node.setup()
        for _ in range(50):
            node.tick()
        t0 = node.osl.t
        os.kill(os.getpid(), signal.SIGUSR1)        # `systemctl kill -s USR1 swingsafe-leg`
        node.tick()
        bus.drain()
        ev = [m for n, m in got if n == "safety/leg"][-1]
        assert (ev.state, ev.fault) == ("estop", "leg computer: SIGUSR1") and ev.safe_t - t0 <= SAFE_S
        node.close()
    finally:
        signal.signal(signal.SIGUSR1, old)
