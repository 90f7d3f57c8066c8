"""Issue 25: each recording's summary, written when it ends, and the list built from summaries only."""
from __future__ import annotations

import json
import os

from schemas import messages as m
from services.common import mcap_io
from services.common.config import Config
from services.common.lockstep import LocalBus, build_nodes
from services.recorder import sessions
from services.recorder.node import RecorderNode


def _node(tmp_path, **kw):
    c = Config()
    c.set("recorder.dir", str(tmp_path / "rec"))
    for k, v in kw.items():
        c.set(k.replace("__", "."), v)
    bus = LocalBus("sim0")
    (node,) = build_nodes([RecorderNode], c, bus)
    return bus, node


def _walk(bus, swings):
    """toe_off events per (controller, tripped?) in order, one trip on each tripped swing."""
    ev, tr = bus.publisher("gait/events"), bus.publisher("truth/trips")
    for i, (ctrl, tripped) in enumerate(swings):
        ev.put(m.GaitEvent(t=float(i), kind="toe_off", swing=i, controller=ctrl))
        ev.put(m.GaitEvent(t=i + 0.4, kind="heel_strike", swing=i, controller=ctrl))
        if tripped:
            for _ in range(2):      # two contacts in one swing: 2 trips, 1 tripped swing
                tr.put(m.TruthTrip(t=i + 0.2, swing=i, controller=ctrl, kind="scuff", point="toe", impulse_ns=0.1))
    bus.drain()


def test_summary_written_when_the_recording_ends(tmp_path):
    out = tmp_path / "rec" / "a.mcap"
    bus, node = _node(tmp_path, recorder__out=str(out), recorder__session="walk 1", recorder__notes="new socket")
    _walk(bus, [("minjerk", True), ("reactive", False), ("minjerk", False), ("reactive", True), ("reactive", False)])
    node.close()
    side = json.loads(sessions.sidecar_path(out).read_text())
    assert side["session"] == "walk 1" and side["notes"] == "new socket" and side["cut"] == ""
    assert side["swings"] == {"minjerk": 2, "reactive": 3}
    assert side["trips"] == {"minjerk": 2, "reactive": 2} and side["tripped_swings"] == {"minjerk": 1, "reactive": 1}
    assert side["bytes"] == out.stat().st_size and side["duration_s"] >= 0 and side["started_utc"]
    inside = mcap_io.read_metadata(out)["session_summary"]          # it travels with the file too
    assert json.loads(inside["swings"]) == side["swings"] and inside["session"] == "walk 1"


def test_list_newest_first_from_summaries_only(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    for i in range(5):
        p = d / f"s{i}.mcap"
        p.write_bytes(b"not an mcap at all: the list must not read it")
        t = 1_700_000_000 + 3600 * i
        sessions.write_sidecar(p, sessions.Tally().summary(session=f"s{i}", notes=f"n{i}", rig="sim0",
                                                           started_wall=t, stopped_wall=t + 90, messages=10))
        os.utime(p, (t, 1_700_000_000 + 100 - i))     # mtimes in the other order: start time decides
    rows = sessions.list_sessions(d)
    assert [r["session"] for r in rows] == ["s4", "s3", "s2", "s1", "s0"]
    assert rows[0]["notes"] == "n4" and rows[0]["duration_s"] == 90 and rows[0]["file"] == "s4.mcap"
    assert sessions.fmt_duration(rows[0]["duration_s"]) == "1:30"


def test_recordings_without_a_sidecar(tmp_path):
    """A simulate file: listed from its metadata through the summary; a cut file: says recover."""
    from services.acquisition.simulate_cmd import simulate

    d = tmp_path / "rec"
    d.mkdir()
    cfg = Config()
    cfg.update({"rig.controller": "minjerk", "rig.seed": 2})
    simulate(cfg, 2.5 / 60, d / "sim.mcap", progress=False)
    data = (d / "sim.mcap").read_bytes()
    (d / "cut.mcap").write_bytes(data[: len(data) // 2])
    rows = {r["file"]: r for r in sessions.list_sessions(d)}
    assert rows["sim.mcap"]["cut"] == "" and rows["sim.mcap"]["session"].startswith("simulate")
    assert abs(rows["sim.mcap"]["duration_s"] - 2.5) < 1e-6 and rows["sim.mcap"]["swings_total"] >= 1
    assert "recover" in rows["cut.mcap"]["cut"]
