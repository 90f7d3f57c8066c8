"""The leg's parts that need no SDK (main environment): the range-sensor driver and its validity
rule, the unit conversion and its inverse, the load-cell gait phase, the safety modes, the feed.
The SDK-backed source is tested in the leg's environment (tests/acquisition/osl_env, run by
test_osl_env.py)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.messages import SensorFrame
from services.acquisition.osl.lidar import NO_RETURN, FedRange, LidarLiteV3HP, validated
from services.acquisition.osl.phase import PhaseDetector, PhaseParams
from services.acquisition.osl.safety import Health, LegSafety, SafetyParams, torque_clamp
from services.acquisition.osl.units import JointCal, LegUnits, Readings, frame_from_readings, readings_from_frame
from services.common.config import Config
from tests.conftest import ROOT

SAMPLE = ROOT / "recordings" / "samples" / "walking_10s.mcap"


# ------------------------------------------------------------------ range sensor
class FakeBus:
    """LIDAR-Lite v3HP registers as its manual gives them; ``script`` is the status per read."""

    def __init__(self, distances_cm, statuses=None, fail_at=()):
        self.d = list(distances_cm)
        self.statuses = list(statuses or [])
        self.fail_at = set(fail_at)
        self.writes = []
        self.reads = 0
        self.closed = False

    def write_byte_data(self, addr, reg, val):
        self.writes.append((addr, reg, val))

    def read_byte_data(self, addr, reg):
        assert reg == LidarLiteV3HP.STATUS
        self.reads += 1
        if self.reads in self.fail_at:
            raise OSError("NACK")
        return self.statuses.pop(0) if self.statuses else 0

    def read_i2c_block_data(self, addr, reg, n):
        assert (reg, n) == (LidarLiteV3HP.FULL_DELAY_HIGH, 2)
        cm = self.d.pop(0)
        return [cm >> 8, cm & 0xFF]

    def close(self):
        self.closed = True


def test_validity_rule_is_the_simulated_sensors():
    assert validated(1.5, 0.05, 6.0) == (1.5, True)
    for bad in (None, math.nan, math.inf, 0.01, 7.0, "x"):
        assert validated(bad, 0.05, 6.0) == NO_RETURN
    assert NO_RETURN.range_m == 0.0          # JSON carries no NaN: 0 when not valid


def test_lidarlite_register_protocol_busy_invalid_and_bus_errors():
    bus = FakeBus([123, 456, 789, 50], statuses=[0, LidarLiteV3HP.BUSY, 0, LidarLiteV3HP.INVALID_SIGNAL, 0, 0])
    s = LidarLiteV3HP(bus=1, min_m=0.05, max_m=6.0, smbus_factory=lambda n: bus, address=0x62)
    s.start()
    assert bus.writes == [(0x62, 0x00, 0x04)]           # a measurement with bias correction started at once
    r = [s.read() for _ in range(5)]
    assert r[0] == (1.23, True)
    assert r[1] == NO_RETURN                              # still busy: a dropout this tick, not a wait
    assert r[2] == (4.56, True)
    assert r[3] == NO_RETURN                              # invalid-signal bit: no return
    assert r[4] == (0.5, True)                            # re-triggered after the invalid one
    assert s.n_invalid == 2
    s.stop()
    assert bus.closed


def test_lidarlite_out_of_range_and_nack():
    bus = FakeBus([3, 700, 200], fail_at={2})
    s = LidarLiteV3HP(min_m=0.05, max_m=6.0, smbus_factory=lambda n: bus)
    s.start()
    assert s.read() == NO_RETURN        # 3 cm < min
    assert s.read() == NO_RETURN        # NACK on the status read: counted, the next tick starts afresh
    assert s.n_bus_errors == 1
    assert s.read() == NO_RETURN        # (re-triggered: nothing to read this tick)
    assert s.read() == NO_RETURN        # 7 m > max
    assert s.read() == (2.0, True)


def test_offline_forms_read_no_return_until_fed():
    s = LidarLiteV3HP(offline=True)
    s.start()                                    # opens no bus
    assert s.read() == NO_RETURN
    s.feed(2.5)
    assert s.read() == (2.5, True)
    assert s.read() == NO_RETURN                 # a feed is for one tick
    f = FedRange(0.05, 6.0)
    f.feed(math.nan)
    assert f.read() == NO_RETURN
    with pytest.raises(RuntimeError):
        LidarLiteV3HP(smbus_factory=lambda n: FakeBus([])).feed(1.0)


# ------------------------------------------------------------------ units
def test_units_round_trip_with_signs_zeros_and_load_signs():
    u = LegUnits(JointCal(-1.0, 12.5), JointCal(1.0, -3.0), (1.0, -1.0, -1.0))
    f = SensorFrame(t=0.5, gyro=[0.1, -0.2, 0.3], accel=[1.0, 0.5, 9.7], range_m=0.82, lidar_valid=True,
                    knee_deg=37.0, knee_vel_dps=100.0, ankle_deg=-8.0, ankle_vel_dps=-20.0, force_n=[10.0, 2.0, 600.0])
    r = readings_from_frame(f, u)
    assert r.knee_enc_rad == pytest.approx(math.radians(-37.0 + 12.5))     # sign −1: the encoder turns the other way
    assert r.force == (10.0, -2.0, -600.0)
    back = frame_from_readings(0.5, r, u, validated(r.range_raw_m, 0.05, 6.0), 100.0, -20.0)
    for k in ("knee_deg", "ankle_deg", "range_m", "lidar_valid"):
        assert getattr(back, k) == pytest.approx(getattr(f, k), abs=1e-12)
    assert back.force_n == pytest.approx(f.force_n) and back.accel == f.accel and back.gyro == f.gyro
    with pytest.raises(ValueError):
        JointCal(0.5, 0.0)


def test_units_from_config_keys():
    cfg = Config()
    cfg.set("osl.knee_encoder_sign", -1.0)
    cfg.set("osl.ankle_encoder_zero_deg", 4.0)
    u = LegUnits.from_config(cfg)
    assert u.knee.joint_deg(math.radians(10.0)) == pytest.approx(-10.0)
    assert u.ankle.joint_deg(math.radians(4.0)) == pytest.approx(0.0)


# ------------------------------------------------------------------ gait phase
def test_phase_from_the_load_cell_matches_the_recorded_events():
    from services.common import mcap_io

    frames, events = [], []
    for _, name, m, _ in mcap_io.read_messages([SAMPLE], topics=["sensors/frame", "gait/events"]):
        (frames if name == "sensors/frame" else events).append(m)
    d = PhaseDetector(PhaseParams.from_config(Config()))
    mine = [e for f in frames for e in d.step(f.t, f.force_n)]
    for kind in ("toe_off", "heel_strike"):
        rec = [e.t for e in events if e.kind == kind]
        got = [e.t for e in mine if e.kind == kind]
        assert len(got) == len(rec) >= 7, kind
        # the rig's load ramps over rig.double_support_s (0.1 s) at each end of stance: a threshold on
        # it fires within a fraction of that ramp of the rig's own event
        assert np.max(np.abs(np.array(got) - np.array(rec))) < 0.03, kind
    assert [e.swing for e in mine if e.kind == "toe_off"] == [e.swing for e in events if e.kind == "toe_off"]


def test_phase_debounce_hysteresis_and_nan():
    d = PhaseDetector(PhaseParams(on_n=80.0, off_n=40.0, debounce_ms=4.0, anchor_ms=150.0, controller="reactive"))
    t = 0.0
    out = []
    for f in [0.0] * 20 + [500.0] * 50 + [30.0] * 2 + [500.0] * 50 + [math.nan] * 10 + [10.0] * 10:
        t += 0.001
        out += [(round(e.t, 3), e.kind) for e in d.step(t, [0.0, 0.0, f])]
    assert [k for _, k in out] == ["toe_off"]          # a 2 ms dip is no step; NaN changes nothing
    assert out[0][0] == pytest.approx(0.137, abs=1e-9)   # below off_n from 0.133, held 4 ms
    assert d.controller == "reactive" and d.swing_index == 1


# ------------------------------------------------------------------ safety
P = SafetyParams(estimate_stale_ms=40.0, lab_timeout_ms=100.0, lab_recover_ms=200.0, frozen_ms=10.0,
                 frozen_motion_deg=0.3, imu_fault_ms=10.0, homing_s=0.5, knee_current_limit_a=20.0,
                 ankle_current_limit_a=25.0)


def run(s, n, t0, h=None, lab_age=lambda t: 0.0, est_age=lambda t: 0.0, phase="stance"):
    out = []
    for i in range(n):
        t = t0 + i * 0.001
        out += s.step(t, phase, h(t) if h else Health(), lab_age(t), est_age(t))
    return out


def test_homing_then_walking_and_the_faults_that_hold():
    s = LegSafety(P)
    tr = run(s, 600, 0.001)
    assert [(x.mode, round(x.t, 3)) for x in tr] == [("walking", 0.501)]
    tr = run(s, 5, 0.601, h=lambda t: Health(encoders_finite=False))
    assert [(x.mode, x.fault, round(x.t, 3)) for x in tr] == [("hold", "nan_sensor", 0.601)]
    assert run(s, 100, 0.606) == [] and s.mode == "hold"                 # latched
    s.reset()
    assert s.mode == "homing"                                           # a reset homes again
    tr = run(s, 600, 0.706)
    assert [(x.mode, round(x.t, 3)) for x in tr] == [("walking", 1.206)]


def test_frozen_encoder_imu_and_over_current():
    s = LegSafety(P)
    run(s, 600, 0.001)
    # the knee motor moves 0.1°/ms while its encoder stays: frozen after the 10 ms window
    tr = run(s, 30, 0.601, h=lambda t: Health(knee_enc_deg=5.0, knee_motor_deg=(t - 0.6) * 100))
    assert tr[0].fault == "frozen_encoder" and tr[0].t - 0.601 <= 0.020
    s = LegSafety(P)
    run(s, 600, 0.001)
    assert run(s, 9, 0.601, h=lambda t: Health(imu_finite=False)) == []  # short: the last good sample
    tr = run(s, 5, 0.610, h=lambda t: Health(imu_finite=False))
    assert tr[0].fault == "nan_sensor" and tr[0].t - 0.601 <= 0.020
    s = LegSafety(P)
    run(s, 600, 0.001)
    tr = run(s, 1, 0.601, h=lambda t: Health(ankle_current_a=-30.0))
    assert tr[0].fault == "over_current" and "ankle" in tr[0].detail
    tr = run(LegSafety(P), 1, 0.001, h=lambda t: Health(knee_current_a=math.nan))
    assert tr[0].fault == "over_current"                                  # a NaN current is no proof of safety


def test_lost_lab_passive_then_back_and_estop_latches():
    s = LegSafety(P)
    run(s, 600, 0.001)
    lost_at = 0.650
    tr = run(s, 200, 0.601, lab_age=lambda t: max(0.0, t - lost_at))
    assert tr[0].mode == "passive" and tr[0].fault == "lost_lab"
    assert tr[0].detected_t == pytest.approx(lost_at + 0.100, abs=1e-9)
    assert 0 <= tr[0].t - tr[0].detected_t <= 0.020
    tr = run(s, 250, 0.801)
    assert [x.mode for x in tr] == ["walking"] and tr[0].t >= 0.801 + 0.2 - 1e-9
    s.request_estop("leg computer: SIGUSR1")
    tr = run(s, 3, 1.1)
    assert [(x.mode, x.fault) for x in tr] == [("estop", "leg computer: SIGUSR1")]
    assert run(s, 500, 1.2, h=lambda t: Health(encoders_finite=False)) == []   # e-stop outranks everything
    s.reset()
    assert s.mode == "homing" and s.estop_source == ""


def test_no_estimate_in_swing_is_flagged_not_a_mode():
    s = LegSafety(P)
    run(s, 600, 0.001)
    run(s, 10, 0.601, est_age=lambda t: 0.05, phase="swing")
    assert s.no_estimate and s.mode == "walking" and s.counts["no_estimate"] == 1


def test_torque_clamp():
    c, clamped = torque_clamp(1.0, 0.2, 100.0, 30.0)
    assert clamped and c == pytest.approx(0.5)
    assert torque_clamp(0.25, 0.2, 100.0, 30.0) == (0.25, False)
    assert torque_clamp(-1.0, 0.2, 100.0, 30.0)[0] == pytest.approx(-0.1)


# ------------------------------------------------------------------ the feed
def test_feed_round_trip(tmp_path):
    from services.acquisition.osl.feed import Feed, write_feed
    from services.common import mcap_io

    cfg = Config()
    cfg.set("osl.knee_encoder_sign", -1.0)
    cfg.set("osl.knee_encoder_zero_deg", 20.0)
    n = write_feed(SAMPLE, tmp_path / "f.npz", cfg, seconds=1.0)
    frames = [m for _, name, m, _ in mcap_io.read_messages([SAMPLE], topics=["sensors/frame"])][:n]
    feed = Feed(tmp_path / "f.npz")
    u = LegUnits.from_config(cfg)
    for f in frames:
        r = feed.next()
        assert u.knee.joint_deg(r.knee_enc_rad) == pytest.approx(f.knee_deg, abs=1e-9)
        assert (r.range_raw_m is not None) == f.lidar_valid
    assert feed.next() is None
    (tmp_path / "bad.npz").write_bytes(b"not a feed")
    from services.common.errors import UserError
    with pytest.raises(UserError, match="not a feed"):
        Feed(tmp_path / "bad.npz")
    with pytest.raises(UserError, match="does not exist"):
        Feed(tmp_path / "none.npz")


# ------------------------------------------------------------------ motion capture as truth (tune-ekf)
def test_mocap_import_gives_tune_ekf_its_truth(tmp_path, capsys):
    from schemas import topics
    from services.cli import main
    from services.common import mcap_io
    from services.common.mcap_write import McapWriter
    from services.estimation.offline import INPUT_TOPICS, extract_samples

    # the sample walk without its truth (a real leg's recording), and its truth as a 200 Hz marker file
    bare = tmp_path / "leg.mcap"
    truth = []
    with McapWriter(bare) as w:
        for r, n, m, lt in mcap_io.read_messages([SAMPLE], samples=False):
            if n.startswith("truth/") or getattr(m, "t", 0.0) > 3.0:       # 3 s of it: two strides
                continue
            w.write(topics.key(r, n) if r else n, m, lt)
    for _r, n, m, _lt in mcap_io.read_messages([SAMPLE], topics=["truth/leg"]):
        if m.t <= 3.0:
            truth.append(m)
    cap = truth[::5]
    rows = ["t,hip_x,hip_z,knee_x,knee_z,ankle_x,ankle_z,heel_x,heel_z,toe_x,toe_z"]
    rows += [",".join(f"{v:.6f}" for v in [m.t] + [c for p in ("hip", "knee", "ankle", "heel", "toe")
                                               for c in (getattr(m, p)[0], getattr(m, p)[2])]) for m in cap]
    (tmp_path / "markers.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "leg+mocap.mcap"
    assert main(["mocap", str(bare), str(tmp_path / "markers.csv"), "--out", str(out)]) == 0
    got = {round(m.t, 6): m for _r, n, m, _lt in mcap_io.read_messages([out], topics=["truth/leg"])}
    ref = {round(m.t, 6): m for m in truth if cap[0].t <= m.t <= cap[-1].t}
    assert set(got) == set(ref)
    # 200 Hz linear interpolation of the foot: an |a| dt²/8 error, dt = 5 ms: 0.1 mm at swing's ~30 m/s²,
    # ~1.5 mm at a landing's ~500 m/s² (the foot stopped within ~10 ms)
    err = np.array([got[k].toe[i] - ref[k].toe[i] for k in ref for i in (0, 2)])
    assert np.max(np.abs(err)) < 3e-3 and np.sqrt(np.mean(err ** 2)) < 3e-4
    assert max(abs(got[k].thigh_angle_deg - ref[k].thigh_angle_deg) for k in ref) < 0.5
    mism = sum(got[k].phase != ref[k].phase for k in ref)
    assert mism < 0.01 * len(ref)               # the phase from the recording's events
    s_got = extract_samples(list(mcap_io.read_messages(out, topics=INPUT_TOPICS)))
    n_swing = sum(m.phase == "swing" for m in ref.values())
    assert s_got["has_truth"] and abs(int(s_got["swing"].sum()) - n_swing) < 0.02 * n_swing
    assert main(["mocap", str(out), str(tmp_path / "markers.csv"), "--out", str(tmp_path / "x.mcap")]) == 2
    (tmp_path / "bad.csv").write_text("t,x\n1,2\n")
    assert main(["mocap", str(bare), str(tmp_path / "bad.csv"), "--out", str(tmp_path / "y.mcap")]) == 2
    assert "header must be" in capsys.readouterr().err
