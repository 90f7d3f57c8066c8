"""The recorder node on the in-process bus: what it writes, control, counters, full disk."""
from __future__ import annotations

import json
import os

from schemas import messages as m
from services.common import auth, mcap_io
from services.common.config import Config
from services.common.lockstep import LocalBus, build_nodes
from services.recorder.node import RecorderNode


def _imu(t):
    return m.Imu(t=t, gyro=[0.0, 0.0, 0.0], accel=[0.0, 0.0, 9.81])


def _cfg(tmp_path, **kw):
    c = Config()
    c.set("recorder.dir", str(tmp_path / "rec"))
    for k, v in kw.items():
        c.set(k.replace("__", "."), v)
    return c


def _node(cfg, rig="sim0"):
    bus = LocalBus(rig)
    (node,) = build_nodes([RecorderNode], cfg, bus)
    return bus, node


def _publish(bus, name, msgs, rig=None):
    pub = bus.publisher(name, rig)
    for x in msgs:
        pub.put(x)
    bus.drain()


def test_records_every_topic_of_its_rig(tmp_path):
    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out), recorder__session="s1", recorder__notes="hello"))
    _publish(bus, "sensors/imu", [_imu(i * 1e-3) for i in range(100)])
    _publish(bus, "sensors/joints", [m.Joints(t=0.0, knee_deg=1, knee_vel_dps=0, ankle_deg=0, ankle_vel_dps=0)])
    _publish(bus, "sensors/imu", [_imu(0.0)], rig="other")        # another rig: not ours
    c = node.counters()
    assert c["recv.sensors/imu"] == 100 and c["recv.sensors/joints"] == 1 and c["recording"] == 1.0
    node.close()
    assert mcap_io.summary_ok(out)
    got = list(mcap_io.read_messages(out))
    assert sum(1 for g in got if g[1] == "sensors/imu") == 100 and {g[0] for g in got} == {"sim0"}
    assert [g[2] for g in got if g[1] == "sensors/imu"] == [_imu(i * 1e-3) for i in range(100)]
    md = mcap_io.read_metadata(out)
    assert md["session"]["rig"] == "sim0" and md["session"]["notes"] == "hello" and md["session"]["session"] == "s1"
    assert md["session"]["software_version"].startswith("0.")
    assert json.loads(md["config"]["recorder.max_loss_s"]) == 1.0
    assert json.loads(md["session_end"]["received"])["sensors/imu"] == 100


def test_all_rigs(tmp_path):
    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out), recorder__all_rigs=True))
    _publish(bus, "sensors/imu", [_imu(0.0)])
    _publish(bus, "sensors/imu", [_imu(0.0), _imu(0.001)], rig="sim1")
    assert node.counters()["recv.sim1/sensors/imu"] == 2
    node.close()
    assert sorted({g[0] for g in mcap_io.read_messages(out)}) == ["sim0", "sim1"]


def test_rig_log_time(tmp_path):
    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out), recorder__log_time="rig"))
    _publish(bus, "sensors/imu", [_imu(2.5), _imu(2.501)])
    node.close()
    assert [lt for _, tp, _, lt in mcap_io.read_messages(out) if tp == "sensors/imu"] == [2_500_000_000, 2_501_000_000]


SECRET = b"test-lab-secret"


def _ctl(cmd, **kw):
    return auth.make_request("recorder.control", {"cmd": cmd, **kw}, SECRET, session="clinician-1")


def test_control_start_stop(tmp_path, monkeypatch):
    monkeypatch.setenv(auth.SECRET_ENV, SECRET.decode())
    bus, node = _node(_cfg(tmp_path))
    states = []
    bus.subscribe_raw("swingsafe/sim0/recorder/state", lambda k, p: states.append(json.loads(p)))
    _publish(bus, "sensors/imu", [_imu(0.0)])          # not recording yet
    assert node.writer is None
    ctl = bus.publisher("recorder/control")
    req = _ctl("start", session="trial 3/a", notes="elicitation")
    ctl.put(req)
    bus.drain()
    assert node.writer is not None and states[-1]["last_ok"] and states[-1]["last_request"] == req.request_id
    assert states[-1]["recording"] is True and states[-1]["session"] == "trial 3/a"
    path = states[-1]["path"]
    assert os.path.basename(path).startswith("trial_3_a_sim0_")
    ctl.put(_ctl("start"))
    bus.drain()
    assert states[-1]["last_ok"] is False and "already recording" in states[-1]["last_reason"]
    _publish(bus, "sensors/imu", [_imu(0.001), _imu(0.002)])
    ctl.put(req)                                       # the same request again: a replay, refused
    bus.drain()
    assert states[-1]["last_ok"] is False and "replayed" in states[-1]["last_reason"]
    stop = _ctl("stop")
    ctl.put(stop)
    bus.drain()
    assert node.writer is None and states[-1]["recording"] is False and states[-1]["last_request"] == stop.request_id
    got = [g for g in mcap_io.read_messages(path) if g[1] == "sensors/imu"]
    assert len(got) == 2 and mcap_io.summary_ok(path)
    assert mcap_io.read_metadata(path)["session"]["notes"] == "elicitation"
    # refused: garbage, an unknown command, an unsigned request, one signed with another secret
    bus._queue.append(("swingsafe/sim0/recorder/control", b"{nonsense"))
    bus.drain()
    ctl.put(_ctl("explode"))
    bus.drain()
    assert "unknown recorder command" in states[-1]["last_reason"]
    unsigned = _ctl("start")
    unsigned.signature = ""
    ctl.put(unsigned)
    bus.drain()
    assert "unsigned" in states[-1]["last_reason"]
    ctl.put(auth.make_request("recorder.control", {"cmd": "start"}, b"other-secret"))
    bus.drain()
    assert "bad signature" in states[-1]["last_reason"]
    assert node.writer is None and node.counters()["control_rejected"] == 5


def test_full_disk_at_start_is_reported_not_raised(tmp_path):
    bus, node = _node(_cfg(tmp_path, recorder__out="/dev/full"))
    assert node.state == "error" and "No space left" in node.state_why
    _publish(bus, "sensors/imu", [_imu(0.0)])
    st = node.status(0.0, 0.0)
    assert st.state == "error" and "No space left" in st.last_error and st.counters["recording"] == 0.0


def test_disk_full_mid_recording(tmp_path):
    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out), recorder__chunk_size_bytes=4096))
    _publish(bus, "sensors/imu", [_imu(i * 1e-3) for i in range(50)])
    node.writer.flush()
    # the disk fills up: from now on every write to the recording's file descriptor fails with ENOSPC
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, node.writer._fh.fileno())
    os.close(full)
    _publish(bus, "sensors/imu", [_imu(0.05 + i * 1e-3) for i in range(500)])   # must not raise
    st = node.status(0.0, 0.0)
    assert st.state == "error" and "No space left" in st.last_error
    assert st.counters["recording"] == 0.0 and st.counters["lost_disk"] >= 1
    assert st.counters["recv.sensors/imu"] == 550
    node.close()
    # what reached the disk before is readable
    assert len(list(mcap_io.read_messages(out))) >= 50
    # a new recording after the operator freed space works
    assert node.start("again") and node.writer is not None and node.state == "ok"
    node.close()


def test_quiet_bus_flushes_on_heartbeat(tmp_path, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(mcap_io.time, "monotonic", lambda: clock[0])
    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out), recorder__max_loss_s=1.0))
    _publish(bus, "sensors/imu", [_imu(0.0)])
    assert node.writer.unflushed == 2          # the recorder/state announcement and the IMU sample
    clock[0] += 0.2
    node.counters()
    assert node.writer.unflushed == 2          # not due yet
    clock[0] += 0.4                              # 0.6 s ≥ max_loss_s − heartbeat period
    node.counters()
    assert node.writer.unflushed == 0
    assert len(list(mcap_io.read_messages(out, topics=["sensors/imu"]))) == 1   # on disk before close: a SIGKILL would keep it
    node.close()


def test_close_writes_the_backlog_first(tmp_path):
    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out)))
    pub = bus.publisher("sensors/imu")
    for i in range(300):
        pub.put(_imu(i * 1e-3))      # queued, not yet delivered (as after a SIGTERM under load)
    assert bus.backlog() >= 300   # (plus the recorder's own state announcement)
    node.close()
    assert len(list(mcap_io.read_messages(out, topics=["sensors/imu"]))) == 300 and mcap_io.summary_ok(out)


def test_lossless_report(tmp_path):
    from services.recorder.check import lossless_report

    out = tmp_path / "a.mcap"
    bus, node = _node(_cfg(tmp_path, recorder__out=str(out)))
    _publish(bus, "sensors/imu", [_imu(i * 1e-3) for i in range(10)])
    st = bus.publisher("status/acquisition")
    st.put(m.Status(service="acquisition", t=0.01, wall_time=0.0, rate_hz=0, lateness_ms=0, drops=0,
                    counters={"published.sensors/imu": 12.0, "pub.sensors/load": 0.0, "plans": 3.0}))
    bus.drain()
    node.close()
    rep = lossless_report(out)
    assert rep["sensors/imu"] == {"published": 12, "recorded": 10, "lost": 2}
    assert rep["sensors/load"] == {"published": 0, "recorded": 0, "lost": 0}
    assert rep["status/acquisition"]["published"] is None
