"""Sessions: MCAP write/read throughput, recorder node throughput, replay pacing, analysis speed.

The MCAP write cost is measured beside the mcap library's own Writer (what McapWriter used before it
wrote the records itself), alternately in one run, in CPU µs per message.

``run(quick)`` returns medians / p99s in the units their names carry.  Replay pacing is measured
against the real clock (publishing into a no-op), the figure behind "replay timing within 5 ms".
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from schemas import messages as m


def _truth(t: float, i: int) -> m.TruthLeg:
    z = [0.01 * (i % 7), 0.0, 0.9]
    return m.TruthLeg(t=t, phase="swing" if (i // 400) % 2 else "stance", swing=i // 800, controller="minjerk",
                      hip=z, knee=z, ankle=z, heel=z, toe=z, thigh_angle_deg=10.0, hip_height_m=0.9, knee_deg=30.0,
                      ankle_deg=0.0, grf_n=[0.0, 0.0, 700.0])


def _session_msgs(seconds: float) -> list[tuple[str, object, int]]:
    out = []
    for i in range(int(seconds * 1000)):
        t = i * 1e-3
        out.append(("swingsafe/sim0/truth/leg", _truth(t, i), int(t * 1e9)))
        out.append(("swingsafe/sim0/sensors/load", m.Load(t=t, force_n=[0.0, 0.0, 700.0]), int(t * 1e9)))
        if i % 400 == 0:
            kind = "toe_off" if (i // 400) % 2 else "heel_strike"
            out.append(("swingsafe/sim0/gait/events", m.GaitEvent(t=t, kind=kind, swing=i // 800, controller="minjerk"),
                        int(t * 1e9)))
    return out


def _session_file(path: Path, msgs) -> None:
    from services.common.mcap_io import McapWriter

    with McapWriter(path) as w:
        for k, msg, lt in msgs:
            w.write(k, msg, lt)


def _mcap_library_file(path: Path, msgs) -> None:
    """The same messages through mcap.Writer, one add_message each (McapWriter's former path)."""
    from mcap.writer import CompressionType, Writer

    from schemas.export import schema_name, schema_text
    from services.common.codec import encode
    from services.common.mcap_io import topic_type

    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="swingsafe", library="bench")
        chans: dict = {}
        for k, msg, lt in msgs:
            cid = chans.get(k)
            if cid is None:
                tp = topic_type(k)
                sid = w.register_schema(schema_name(tp), "jsonschema", schema_text(tp).encode())
                cid = chans[k] = w.register_channel(k, "json", sid)
            w.add_message(cid, lt, encode(msg), lt)
        w.finish()


def run(quick: bool = False) -> dict:
    from services.analysis import metrics
    from services.analysis.session import Session
    from services.common import mcap_io
    from services.common.config import Config
    from services.common.lockstep import LocalBus, build_nodes
    from services.recorder import replay as rp
    from services.recorder.node import RecorderNode

    out: dict = {}
    seconds = 5.0 if quick else 30.0
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        # -- write (McapWriter beside the mcap library's Writer, alternately, CPU time) / read
        msgs = _session_msgs(seconds)
        n = len(msgs)
        cpu = {"fast": [], "lib": []}
        for _ in range(3):
            for name, fn, f in (("fast", _session_file, "s.mcap"), ("lib", _mcap_library_file, "lib.mcap")):
                c0 = time.process_time()
                fn(d / f, msgs)
                cpu[name].append((time.process_time() - c0) / n * 1e6)
        out["mcap_write_cpu_us_per_msg"] = round(float(np.median(cpu["fast"])), 3)
        out["mcap_write_cpu_us_per_msg_mcap_library"] = round(float(np.median(cpu["lib"])), 3)
        out["mcap_write_msgs_per_cpu_s"] = round(1e6 / out["mcap_write_cpu_us_per_msg"])
        out["mcap_bytes_per_msg"] = round((d / "s.mcap").stat().st_size / n, 1)
        out["mcap_bytes_per_msg_mcap_library"] = round((d / "lib.mcap").stat().st_size / n, 1)
        t0 = time.perf_counter()
        k = sum(1 for _ in mcap_io.read_messages(d / "s.mcap"))
        out["mcap_read_decode_msgs_per_s"] = round(k / (time.perf_counter() - t0))
        # -- analysis of a session
        cfg = Config()
        t0 = time.perf_counter()
        s = Session.load(d / "s.mcap")
        metrics.analyze([s], cfg, estimation=False)
        out["analysis_s_per_session_minute"] = round((time.perf_counter() - t0) / (seconds / 60.0), 3)
        # -- recorder node throughput (in-process bus, JSON payloads as from zenoh)
        c = cfg.copy()
        c.set("recorder.out", str(d / "r.mcap"))
        bus = LocalBus("sim0")
        (node,) = build_nodes([RecorderNode], c, bus)
        pub = bus.publisher("truth/leg")
        nrec = 5000 if quick else 30000
        msgs = [_truth(i * 1e-3, i) for i in range(nrec)]
        t0 = time.perf_counter()
        for x in msgs:
            pub.put(x)
        bus.drain()
        out["recorder_msgs_per_s_incl_encode"] = round(nrec / (time.perf_counter() - t0))
        node.close()
        # -- replay pacing against the real clock: 6 topics at 1 kHz
        items = [(int(i * 1e6), f"swingsafe/sim0/t{j}", b"{}") for i in range(1000 if quick else 5000) for j in range(6)]
        st = rp.replay(lambda: items, lambda k, p: None)
        lat = np.abs(np.asarray(st.lateness_s)) * 1e3
        out["replay_lateness_ms_p50"] = round(float(np.percentile(lat, 50)), 4)
        out["replay_lateness_ms_p99"] = round(float(np.percentile(lat, 99)), 4)
        out["replay_lateness_ms_max"] = round(float(lat.max()), 4)
        out["replay_within_5ms_frac"] = round(float(np.mean(lat <= 5.0)), 6)
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=2))
