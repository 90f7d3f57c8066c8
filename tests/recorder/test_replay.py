"""Replay pacing (deterministic clock), replay items, recover command, offline re-run."""
from __future__ import annotations

import threading

import pytest

from schemas import messages as m
from services.cli import main
from services.common import mcap_io
from services.common.config import Config
from services.common.runtime import Node
from services.recorder import replay as rp


class FakeClock:
    """A clock that only moves when the replay sleeps (plus a fixed cost per publish)."""

    def __init__(self, publish_cost=0.0):
        self.now = 1000.0
        self.publish_cost = publish_cost
        self.sleeps = []

    def clock(self):
        return self.now

    def sleep(self, s):
        assert s > 0
        self.sleeps.append(s)
        self.now += s


def test_replay_keeps_original_timing():
    fc = FakeClock()
    sent = []
    items = [(0, "k/a", b"1"), (1_000_000, "k/b", b"2"), (1_000_000, "k/a", b"3"), (500_000_000, "k/a", b"4"),
             (500_400_000, "k/a", b"5")]

    def publish(k, p):
        sent.append((fc.now, k, p))
        fc.now += 0.0001  # publishing takes 0.1 ms

    st = rp.replay(lambda: items, publish, clock=fc.clock, sleep=fc.sleep, spin_s=0.0)
    t0 = sent[0][0]
    offsets = [s[0] - t0 for s in sent]
    # every message goes out at its original offset (or right after a publish that overran it)
    assert offsets == pytest.approx([0.0, 0.001, 0.0011, 0.5, 0.5004], abs=1e-9)
    assert [s[2] for s in sent] == [b"1", b"2", b"3", b"4", b"5"]
    assert st.messages == 5 and max(st.lateness_s) < 0.005
    # twice as fast
    fc2, sent2 = FakeClock(), []
    rp.replay(lambda: items, lambda k, p: sent2.append(fc2.now), speed=2.0, clock=fc2.clock, sleep=fc2.sleep, spin_s=0.0)
    assert [s - sent2[0] for s in sent2] == pytest.approx([0, 0.0005, 0.0005, 0.25, 0.2502], abs=1e-9)


def test_replay_loop_until_stopped():
    fc = FakeClock()
    stop = threading.Event()
    sent = []

    def publish(k, p):
        sent.append(p)
        if len(sent) == 7:
            stop.set()

    st = rp.replay(lambda: [(0, "k", b"a"), (10, "k", b"b"), (20, "k", b"c")], publish, loop=True, stop=stop,
                   clock=fc.clock, sleep=fc.sleep, spin_s=0.0)
    assert sent == [b"a", b"b", b"c"] * 2 + [b"a"] and st.loops == 2


def _rec(path, n=20):
    with mcap_io.McapWriter(path) as w:
        for i in range(n):
            w.write("swingsafe/sim0/sensors/imu", m.Imu(t=i * 1e-3, gyro=[0, 0, 0], accel=[0, 0, 9.81]), i * 1_000_000)
            w.write("swingsafe/sim0/status/acquisition", m.Status(service="acquisition", t=0.0, wall_time=0.0,
                                                                rate_hz=0, lateness_ms=0, drops=0), i * 1_000_000)


def test_replay_items_skip_status_and_move_rig(tmp_path):
    p = tmp_path / "a.mcap"
    _rec(p)
    items = list(rp.replay_items(p, rig="lab2"))
    assert len(items) == 20 and {k for _, k, _ in items} == {"swingsafe/lab2/sensors/imu"}
    assert len(list(rp.replay_items(p, all_topics=True))) == 40
    assert items[3][2] == mcap_io._ENCODER.encode(m.Imu(t=0.003, gyro=[0, 0, 0], accel=[0, 0, 9.81]))


def test_recover_command(tmp_path, capsys):
    p = tmp_path / "a.mcap"
    w = mcap_io.McapWriter(p, chunk_size=512)
    for i in range(300):
        w.write("swingsafe/sim0/sensors/imu", m.Imu(t=i * 1e-3, gyro=[0, 0, 0], accel=[0, 0, 9.81]), i)
    w.flush()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(p.read_bytes())   # a file as a SIGKILL leaves it: no summary, no footer
    w.close()
    assert main(["recover", str(cut)]) == 0
    out = capsys.readouterr().out
    fixed = tmp_path / "cut.recovered.mcap"
    assert "was cut short" in out and mcap_io.summary_ok(fixed)
    assert len(list(mcap_io.read_messages(fixed))) == 300
    assert main(["recover", str(tmp_path / "missing.mcap")]) == 2
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "missing.mcap" in capsys.readouterr().err


class EchoEstimator(Node):
    """A stand-in estimation node: one estimate/leg per IMU sample, with a tunable offset."""
    name = "estimation"

    def setup(self):
        self.pub = self.publisher("estimate/leg")
        self.subscribe("sensors/imu", self.on_imu)

    def on_imu(self, msg):
        z = 0.9 + self.cfg["recorder.max_loss_s"]  # any key stands for "a parameter under test"
        self.pub.put(m.EstimateLeg(t=msg.t, q=[1, 0, 0, 0], p=[0, 0, z], v=[0, 0, 0], hip=[0, 0, z], knee=[0, 0, 0.5],
                                   ankle=[0, 0, 0.1], heel=[0, 0, 0], toe=[0, 0, 0], thigh_angle_deg=0.0,
                                   hip_height_m=z, cov_diag=[0.0] * 10))


def test_rerun_replaces_the_stage_outputs(tmp_path):
    src = tmp_path / "a.mcap"
    with mcap_io.McapWriter(src, metadata={"session": {"rig": "sim0"}}) as w:
        for i in range(10):
            w.write("swingsafe/sim0/sensors/imu", m.Imu(t=i * 1e-3, gyro=[0, 0, 0], accel=[0, 0, 9.81]), i * 1_000_000)
            w.write("swingsafe/sim0/estimate/leg", b'{"old": true}', i * 1_000_000 + 1)   # replaced
    cfg = Config()
    cfg.set("recorder.max_loss_s", 0.5)
    res = rp.rerun([src], ["estimation"], cfg, tmp_path / "b.mcap", node_classes={"estimation": EchoEstimator})
    got = list(mcap_io.read_messages(tmp_path / "b.mcap"))
    est = [g for g in got if g[1] == "estimate/leg"]
    assert len(est) == 10 and all(isinstance(g[2], m.EstimateLeg) and g[2].hip_height_m == 1.4 for g in est)
    assert [g[3] for g in est] == [i * 1_000_000 for i in range(10)]   # logged at their input's time
    assert sum(g[1] == "sensors/imu" for g in got) == 10 and res["inputs"] == 10
    md = mcap_io.read_metadata(tmp_path / "b.mcap")
    assert md["rerun"]["services"] == "estimation" and md["session"]["rig"] == "sim0"
    with pytest.raises(Exception, match="only estimation"):
        rp.rerun([src], ["acquisition"], cfg, tmp_path / "c.mcap")
