"""The library-based writer: every channel has a Foxglove-ready schema, the viz/* views Foxglove shows
with no layout work, the zstd level, and the views the same from Structs (simulate) as from bytes
(the recorder) (issue 15)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from schemas import messages as m
from services.common import mcap_io
from services.common.codec import encode
from services.common.mcap_write import _spline_at
from tests.common.foxglove_parser import parse_json_schema

R = "swingsafe/sim0/"


def _leg(t, i):
    x = 1.2 * t
    return m.TruthLeg(t=t, phase="swing" if (i // 400) % 2 else "stance", swing=i // 800, controller="reactive",
                      hip=[x, 0.0, 0.9], knee=[x + 0.05, 0.0, 0.48], ankle=[x, 0.0, 0.08], heel=[x - 0.06, 0.0, 0.02],
                      toe=[x + 0.18, 0.0, 0.01], thigh_angle_deg=10.0, hip_height_m=0.9, knee_deg=20.0 + i % 7,
                      ankle_deg=0.0, grf_n=[0.0, 0.0, 700.0])


def _frame(t):
    return m.SensorFrame(t=t, gyro=[0, 0, 0], accel=[0, 0, 9.81], range_m=0.5, lidar_valid=True,
                         knee_deg=30.0 + t, knee_vel_dps=0.0, ankle_deg=-5.0, ankle_vel_dps=0.0, force_n=[0, 0, 700.0])


def _items(seconds=2.0):
    """(key, msg) of a batched session at rig time, as the live lab publishes it."""
    out, truth, frames = [], [], []
    plan = m.PlanTrajectory(t=0.5, swing=0, controller="reactive", status="ok", solve_ms=1.0, swing_time=0.1,
                            knee=m.Spline(knots_s=[0.0, 0.2, 0.6], coeffs=[[10, 5, 0, 0, 0, 0], [15, 2, 1, 0, 0, 0]]),
                            ankle=m.Spline(knots_s=[0.0, 0.6], coeffs=[[-2, 1, 0, 0, 0, 0]]))
    for i in range(1, int(seconds * 1000) + 1):
        t = i / 1000
        truth.append(_leg(t, i))
        frames.append(_frame(t))
        if i % 10 == 0:
            out.append((R + "sensors/batch", m.SensorBatch(t=t, frames=frames)))
            out.append((R + "truth/batch", m.TruthBatch(t=t, samples=truth)))
            truth, frames = [], []
        if i == 500:
            out.append((R + "plan/trajectory", plan))
            out.append((R + "gait/events", m.GaitEvent(t=t, kind="toe_off", swing=0, controller="reactive")))
        if i == 700:
            out.append((R + "truth/trips", m.TruthTrip(t=t, swing=0, controller="reactive", kind="scuff",
                                                       point="toe", impulse_ns=0.2, position=[0.8, 0.0, 0.0])))
    out.append((R + "recorder/state", b'{"recording": true, "session": "s"}'))
    out.append(("other/key", b'{"x": 1}'))
    return out


def _write(path, items, **kw):
    with mcap_io.McapWriter(path, **kw) as w:
        for k, msg in items:
            w.write(k, msg, round(getattr(msg, "t", 2.0) * 1e9))


def _write_raw(path, items, **kw):
    with mcap_io.McapWriter(path, **kw) as w:
        for k, msg in items:
            w.write(k, msg if isinstance(msg, bytes) else encode(msg), round(getattr(msg, "t", 2.0) * 1e9))


def test_every_channel_has_a_schema_foxglove_parses(tmp_path):
    p = tmp_path / "a.mcap"
    _write(p, _items())
    with open(p, "rb") as fh:
        s = make_reader(fh).get_summary()
    names = {}
    for c in s.channels.values():
        assert c.schema_id != 0, c.topic
        sc = s.schemas[c.schema_id]
        assert sc.encoding == "jsonschema"
        parse_json_schema(json.loads(sc.data), sc.name)      # raises as Foxglove would
        names[c.topic] = sc.name
    assert names[R + "viz/leg"] == "foxglove.SceneUpdate" and names[R + "viz/tf"] == "foxglove.FrameTransforms"
    assert names[R + "viz/log"] == "foxglove.Log" and names[R + "viz/joints"] == "swingsafe.VizJoints"
    assert names[R + "recorder/state"] == "swingsafe.RecorderState" and names["other/key"] == "swingsafe.RawJson"


def test_views_rates_and_content(tmp_path):
    p = tmp_path / "a.mcap"
    _write(p, _items(seconds=2.0))
    got = {}
    for rig, name, msg, lt in mcap_io.read_messages(p, topics=["viz/*"]):
        got.setdefault(name, []).append((lt, msg))
    # the leg at 50 Hz of rig time (2 s: 100 scenes, each with its transform), not at 1 kHz
    assert len([x for x in got["viz/leg"] if x[1]["entities"][0]["id"] == "leg"]) == 100
    assert len(got["viz/tf"]) == len([x for x in got["viz/leg"] if x[1]["entities"][0]["id"] == "leg"])
    lt, scene = got["viz/leg"][-1]
    ent = scene["entities"][0]
    leg = _leg(lt / 1e9, round(lt / 1e6))
    pts = np.array([[q["x"], q["y"], q["z"]] for q in ent["lines"][0]["points"]])
    assert np.allclose(pts, [leg.hip, leg.knee, leg.ankle, leg.heel, leg.toe, leg.ankle], atol=1e-4)
    assert ent["frame_id"] == "world" and got["viz/tf"][-1][1]["transforms"][0]["child_frame_id"] == "hip"
    # the trip: a red marker with a 1 s lifetime, and a WARNING line; the toe-off an INFO line
    trip = [x for x in got["viz/leg"] if x[1]["entities"][0]["id"].startswith("trip")]
    assert len(trip) == 1 and trip[0][1]["entities"][0]["lifetime"] == {"sec": 1, "nsec": 0}
    logs = [x[1] for x in got["viz/log"]]
    assert [g["level"] for g in logs] == [2, 3] and "TRIP scuff" in logs[1]["message"]
    # joints at 100 Hz (one per batch) with the plan evaluated at the current swing time, null outside it
    js = {round(x[1]["t"], 3): x[1] for x in got["viz/joints"]}
    assert len(js) == 200
    assert js[0.49]["knee_plan_deg"] is None
    # at t = 0.61: swing time 0.1 + 0.11 = 0.21, segment 1 at tau = 0.025
    assert js[0.61]["knee_plan_deg"] == pytest.approx(15 + 2 * 0.025 + 0.025 ** 2, abs=1e-4)
    assert js[0.61]["knee_deg"] == pytest.approx(30.61)
    assert js[0.55]["knee_plan_deg"] == pytest.approx(10 + 5 * 0.75)
    assert js[0.55]["ankle_plan_deg"] == pytest.approx(-2 + 0.15 / 0.6)


def test_views_from_bytes_equal_views_from_structs(tmp_path):
    """The recorder writes payloads as received, simulate writes Structs: the same views either way."""
    a, b = tmp_path / "s.mcap", tmp_path / "b.mcap"
    items = _items(seconds=1.0)
    _write(a, items)
    _write_raw(b, items)
    va = [(n, x, lt) for _, n, x, lt in mcap_io.read_messages(a, topics=["viz/*"])]
    vb = [(n, x, lt) for _, n, x, lt in mcap_io.read_messages(b, topics=["viz/*"])]
    assert va == vb and len(va) > 100


def test_no_views_when_off_and_batches_still_expand(tmp_path):
    p = tmp_path / "a.mcap"
    _write(p, _items(seconds=0.5), foxglove=False)
    assert not [1 for _ in mcap_io.read_messages(p, topics=["viz/*"])]
    legs = [msg for _, name, msg, _ in mcap_io.read_messages(p, topics=["truth/leg"])]
    assert [round(x.t, 3) for x in legs] == [round(i / 1000, 3) for i in range(1, 501)]


def test_zstd_level_reaches_the_library_writer(tmp_path):
    a, b = tmp_path / "l1.mcap", tmp_path / "l19.mcap"
    items = _items(seconds=1.0)
    _write(a, items, zstd_level=1)
    _write(b, items, zstd_level=19)
    assert b.stat().st_size < a.stat().st_size      # level 19 compresses harder: the level was used
    ra = [x[1:] for x in mcap_io.read_messages(a)]
    assert ra == [x[1:] for x in mcap_io.read_messages(b)] and len(ra) > 3000
    with open(b, "rb") as fh:
        assert {ci.compression for ci in make_reader(fh).get_summary().chunk_indexes} == {"zstd"}
    with pytest.raises(ValueError):
        mcap_io.McapWriter(tmp_path / "x.mcap", zstd_level=0)


def test_spline_at_matches_the_planners_quintic():
    from services.planning.spline import PiecewiseQuintic

    rng = np.random.default_rng(3)
    knots = np.cumsum(rng.uniform(0.05, 0.2, 5))
    coeffs = rng.normal(0, 0.3, (4, 6))
    pq = PiecewiseQuintic(knots, coeffs)
    sp = pq.to_msg()
    for s in np.linspace(knots[0], knots[-1], 37):
        assert _spline_at(sp, float(s)) == pytest.approx(math.degrees(float(pq.eval(s))), abs=2e-4)
    assert _spline_at(sp, knots[0] - 0.01) is None and _spline_at(sp, knots[-1] + 0.01) is None


def test_copying_a_recording_does_not_double_its_views(tmp_path):
    """replay --rerun and other copies write a recording's viz/* through a writer that makes its own."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _write(a, _items(seconds=0.5))
    with mcap_io.McapWriter(b) as w:
        for rig, name, data, lt in mcap_io.read_messages(a, decode=False):
            w.write(f"swingsafe/{rig}/{name}" if rig else name, data, lt)
    va = [(n, x) for _, n, x, _ in mcap_io.read_messages(a, topics=["viz/*"])]
    assert va == [(n, x) for _, n, x, _ in mcap_io.read_messages(b, topics=["viz/*"])] and va


@pytest.mark.parametrize("chunk_size", [4096, 1 << 20])
def test_fast_add_writes_the_library_writers_bytes(tmp_path, chunk_size):
    """The one-pack add (issue 25) beside the library's add_message: byte-identical files, views,
    flushes, chunk boundaries and all."""
    items = [(k, encode(v) if not isinstance(v, bytes) else v) for k, v in _items(1.5)]
    files = []
    for fast in (False, True):
        p = tmp_path / f"fast_{fast}.mcap"
        with mcap_io.McapWriter(p, chunk_size=chunk_size, fast=fast, metadata={"session": {"rig": "sim0"}}) as w:
            for i, (k, data) in enumerate(items):
                w.write(k, data, 1_000_000 * (i + 1))
                if i % 97 == 0:
                    w.flush()
        files.append(p.read_bytes())
    assert files[0] == files[1]
    assert mcap_io.info(tmp_path / "fast_True.mcap").messages > len(items)       # views included
