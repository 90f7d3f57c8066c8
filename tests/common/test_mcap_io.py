"""MCAP I/O: round trip, crash tolerance, unknown topics, undecodable payloads, recovery."""
from __future__ import annotations

import json
import struct

import pytest
from mcap.reader import make_reader

from schemas import messages as m
from schemas.export import schema_name, schema_text
from services.common import mcap_io
from services.common.errors import UserError


def _imu(t):
    return m.Imu(t=t, gyro=[t, 0.0, -t], accel=[0.0, 0.0, 9.81])


def _joints(t):
    return m.Joints(t=t, knee_deg=10 * t, knee_vel_dps=1.0, ankle_deg=-t, ankle_vel_dps=0.0)


def _write_session(path, n=200, chunk_size=4096, close=True):
    w = mcap_io.McapWriter(path, metadata={"session": {"rig": "sim0", "notes": "unit test"}},
                           chunk_size=chunk_size)
    for i in range(n):
        t = i * 1e-3
        w.write("swingsafe/sim0/sensors/imu", _imu(t), int(round(t * 1e9)))
        w.write("swingsafe/sim0/sensors/joints", _joints(t), int(round(t * 1e9)) + 1)
    if close:
        w.close()
    return w


def test_round_trip(tmp_path):
    p = tmp_path / "a.mcap"
    _write_session(p, n=300)
    out = list(mcap_io.read_messages(p))
    assert len(out) == 600
    times = [lt for *_, lt in out]
    assert times == sorted(times)
    rig, topic, msg, lt = out[2]
    assert (rig, topic) == ("sim0", "sensors/imu")
    assert msg == _imu(0.001) and lt == 1_000_000
    assert isinstance(out[3][2], m.Joints) and out[3][2] == _joints(0.001)
    # topic filter by name or by key
    assert len(list(mcap_io.read_messages(p, topics=["sensors/joints"]))) == 300
    assert len(list(mcap_io.read_messages(p, topics=["swingsafe/sim0/sensors/imu"]))) == 300
    assert len(list(mcap_io.read_messages(p, topics=["sensors/*"]))) == 600
    assert len(list(mcap_io.read_messages(p, topics=["swingsafe/sim0/sensors/j*"]))) == 300
    raw = next(iter(mcap_io.read_messages(p, decode=False)))[2]
    assert json.loads(raw)["t"] == 0.0
    assert mcap_io.read_metadata(p)["session"] == {"rig": "sim0", "notes": "unit test"}


def test_file_is_standard_mcap_with_jsonschema(tmp_path):
    p = tmp_path / "a.mcap"
    _write_session(p, n=50)
    assert mcap_io.summary_ok(p)
    with open(p, "rb") as fh:
        r = make_reader(fh)
        s = r.get_summary()
        assert s.statistics.message_count == 100
        by_topic = {c.topic: c for c in s.channels.values()}
        ch = by_topic["swingsafe/sim0/sensors/imu"]
        assert ch.message_encoding == "json"
        sc = s.schemas[ch.schema_id]
        assert sc.encoding == "jsonschema" and sc.name == schema_name(m.Imu) == "swingsafe.Imu"
        assert sc.data.decode() == schema_text(m.Imu)
        n = sum(1 for _ in r.iter_messages(log_time_order=True))
        assert n == 100


def test_merge_across_files_in_log_time_order(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with mcap_io.McapWriter(a, chunk_size=256) as w:
        for i in range(0, 100, 2):
            w.write("swingsafe/sim0/sensors/imu", _imu(i), i)
    with mcap_io.McapWriter(b, chunk_size=256) as w:
        for i in range(1, 100, 2):
            w.write("swingsafe/sim1/sensors/imu", _imu(i), i)
    out = list(mcap_io.read_messages([a, b]))
    assert [lt for *_, lt in out] == list(range(100))
    assert {r for r, *_ in out} == {"sim0", "sim1"}


def test_out_of_order_within_chunk_is_sorted(tmp_path):
    p = tmp_path / "a.mcap"
    with mcap_io.McapWriter(p) as w:
        for lt in [5, 3, 9, 1]:
            w.write("swingsafe/sim0/sensors/imu", _imu(lt), lt)
    assert [lt for *_, lt in mcap_io.read_messages(p)] == [1, 3, 5, 9]


def test_truncated_file_reads_up_to_last_complete_chunk(tmp_path):
    p = tmp_path / "crash.mcap"
    w = mcap_io.McapWriter(p, chunk_size=1 << 30, compression="zstd")
    for i in range(500):
        w.write("swingsafe/sim0/sensors/imu", _imu(i * 1e-3), i * 1_000_000)
    w.flush()  # one complete chunk of 500 on disk
    size_one = p.stat().st_size
    for i in range(500, 700):
        w.write("swingsafe/sim0/sensors/imu", _imu(i * 1e-3), i * 1_000_000)
    w.flush()
    size_two = p.stat().st_size
    # simulate a crash in the middle of the second chunk: cut the file inside it
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: size_one + (size_two - size_one) // 3])
    st = mcap_io.ReadStats()
    out = list(mcap_io.read_messages(cut, stats=st))
    assert len(out) == 500 and out[-1][2] == _imu(0.499)
    assert str(cut) in st.truncated
    assert not mcap_io.summary_ok(cut)
    # the uncut (but unfinished) file has both chunks
    assert len(list(mcap_io.read_messages(p))) == 700
    w.close()


def test_recover_rebuilds_summary(tmp_path):
    p = tmp_path / "crash.mcap"
    w = _write_session(p, n=400, chunk_size=2048, close=False)
    w.flush()
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.9)])
    before = list(mcap_io.read_messages(cut))
    fixed = tmp_path / "fixed.mcap"
    inf = mcap_io.recover(cut, fixed)
    assert inf.complete and mcap_io.summary_ok(fixed)
    after = list(mcap_io.read_messages(fixed))
    assert after == before and 0 < len(after) < 800
    md = mcap_io.read_metadata(fixed)
    assert md["session"]["rig"] == "sim0" and md["recovery"]["source_complete"] == "False"
    with open(fixed, "rb") as fh:
        s = make_reader(fh).get_summary()
    assert s.statistics.message_count == len(after)
    assert {sc.name for sc in s.schemas.values()} == {"swingsafe.Imu", "swingsafe.Joints"}
    w.close()
    with pytest.raises(UserError):
        mcap_io.recover(fixed, fixed)


def test_unknown_topic_and_non_swingsafe_key(tmp_path):
    p = tmp_path / "u.mcap"
    with mcap_io.McapWriter(p) as w:
        w.write("swingsafe/sim0/recorder/control", b'{"cmd": "start"}', 1)
        w.write("other/thing", {"a": 1}, 2)
    out = list(mcap_io.read_messages(p))
    assert out == [("sim0", "recorder/control", {"cmd": "start"}, 1), ("", "other/thing", {"a": 1}, 2)]
    inf = mcap_io.info(p)
    # every channel has a schema (Lichtblick refuses schema id 0): the recorder's control request is a
    # ParamSet, and a key outside the topic map gets the catch-all RawJson
    assert inf.schemas == {"swingsafe/sim0/recorder/control": "swingsafe.ParamSet", "other/thing": "swingsafe.RawJson"}


def test_corrupt_payload_is_counted_and_skipped(tmp_path):
    p = tmp_path / "c.mcap"
    with mcap_io.McapWriter(p) as w:
        w.write("swingsafe/sim0/sensors/imu", _imu(0.0), 0)
        w.write("swingsafe/sim0/sensors/imu", b"{not json", 1)
        w.write("swingsafe/sim0/sensors/imu", b'{"t": 0.002, "gyro": [1, 2]}', 2)  # fails validation
        w.write("swingsafe/sim0/sensors/imu", _imu(0.003), 3)
    st = mcap_io.ReadStats()
    out = list(mcap_io.read_messages(p, stats=st))
    assert [lt for *_, lt in out] == [0, 3]
    assert st.undecodable == {"swingsafe/sim0/sensors/imu": 2} and st.undecodable_total == 2
    # raw mode does not decode, so nothing is dropped
    assert len(list(mcap_io.read_messages(p, decode=False))) == 4


def test_bad_files_raise_user_error(tmp_path):
    with pytest.raises(UserError, match="no such recording"):
        list(mcap_io.read_messages(tmp_path / "missing.mcap"))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not mcap at all")
    with pytest.raises(UserError, match="not an MCAP"):
        list(mcap_io.read_messages(junk))
    with pytest.raises(UserError):
        mcap_io.read_metadata(junk)


def test_garbage_after_header_is_a_truncation_not_a_crash(tmp_path):
    p = tmp_path / "g.mcap"
    _write_session(p, n=100, chunk_size=1024)
    with open(p, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) > 4
    c = chunks[len(chunks) // 2]
    data = bytearray(p.read_bytes())
    mid = c.chunk_start_offset + c.chunk_length - 20  # inside the compressed records of that chunk
    data[mid:mid + 8] = b"\xff" * 8
    p.write_bytes(bytes(data))
    st = mcap_io.ReadStats()
    out = list(mcap_io.read_messages(p, stats=st))
    assert 0 < len(out) < 200
    assert st.errors


def test_flush_interval(tmp_path, monkeypatch):
    p = tmp_path / "f.mcap"
    clock = [0.0]
    monkeypatch.setattr(mcap_io.time, "monotonic", lambda: clock[0])
    w = mcap_io.McapWriter(p, chunk_size=1 << 30, flush_interval_s=0.5)
    w.write("swingsafe/sim0/sensors/imu", _imu(0.0), 0)
    assert len(list(mcap_io.read_messages(p))) == 0   # still buffered
    clock[0] = 0.6
    w.write("swingsafe/sim0/sensors/imu", _imu(0.1), 1)   # this write triggers the flush
    assert len(list(mcap_io.read_messages(p))) == 2
    w.close()
    with pytest.raises(ValueError):
        w.write("swingsafe/sim0/sensors/imu", _imu(0.2), 2)


def _record_at(data: bytes, off: int) -> tuple[int, bytes]:
    op, n = struct.unpack_from("<BQ", data, off)
    return op, data[off + 9: off + 9 + n]


@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_indexes_and_statistics_are_exact(tmp_path, compression):
    """Every index in the file points at the record it names (what Foxglove seeks by)."""
    import zlib

    import lz4.frame
    import zstandard

    p = tmp_path / "i.mcap"
    keys = ["swingsafe/sim0/sensors/imu", "swingsafe/sim0/sensors/joints", "other/raw"]
    with mcap_io.McapWriter(p, chunk_size=3000, compression=compression, metadata={"a": {"x": "1"}}) as w:
        for i in range(400):
            w.write(keys[0], _imu(i * 1e-3), 10 * i)
            w.write(keys[1], _joints(i * 1e-3), 10 * i + 1)
            if i % 50 == 0:
                w.write(keys[2], b'{"i": %d}' % i, 10 * i + 2)
                w.add_metadata(f"m{i}", {"i": i})
    data = p.read_bytes()
    with open(p, "rb") as fh:
        r = make_reader(fh)
        s = r.get_summary()
        seen = [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in r.iter_messages(log_time_order=False)]
        metas = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    st = s.statistics
    assert st.message_count == len(seen) == 808 and st.chunk_count == len(s.chunk_indexes) > 5
    assert st.channel_count == 3 and st.schema_count == 3 and st.metadata_count == 9
    assert (st.message_start_time, st.message_end_time) == (0, 3991)
    by_id = {c.id: c.topic for c in s.channels.values()}
    assert {by_id[c]: n for c, n in st.channel_message_counts.items()} == {keys[0]: 400, keys[1]: 400, keys[2]: 8}
    assert metas["m350"] == {"i": "350"} and metas["a"] == {"x": "1"}
    for mi in s.metadata_indexes:
        assert _record_at(data, mi.offset)[0] == 0x0C
    indexed = 0
    for ci in s.chunk_indexes:
        op, body = _record_at(data, ci.chunk_start_offset)
        assert op == 0x06 and 9 + len(body) == ci.chunk_length
        t0, t1, usize, crc = struct.unpack_from("<QQQI", body)
        comp = body[32:32 + struct.unpack_from("<I", body, 28)[0]].decode()
        raw = body[32 + len(comp) + 8:]
        assert (t0, t1, comp, len(raw)) == (ci.message_start_time, ci.message_end_time, ci.compression, ci.compressed_size)
        recs = {"": lambda b: b, "zstd": lambda b: zstandard.ZstdDecompressor().decompress(b, max_output_size=usize),
                "lz4": lz4.frame.decompress}[comp](raw)
        assert len(recs) == usize == ci.uncompressed_size and zlib.crc32(recs) == crc
        total = 0
        for cid, off in ci.message_index_offsets.items():
            op, mi = _record_at(data, off)
            assert op == 0x07 and struct.unpack_from("<H", mi)[0] == cid
            total += 9 + len(mi)
            pairs = struct.unpack_from(f"<{(len(mi) - 6) // 8}Q", mi, 6)
            for lt, o in zip(pairs[::2], pairs[1::2]):
                mop, msg = _record_at(recs, o)
                assert mop == 0x05 and struct.unpack_from("<HIQ", msg)[::2] == (cid, lt)
                indexed += 1
        assert total == ci.message_index_length
    assert indexed == 808
    # sequence numbers count per channel; raw payloads are kept byte for byte
    imu = [x for x in seen if x[0] == keys[0]]
    assert [x[2] for x in imu] == list(range(400))
    assert [x[3] for x in seen if x[0] == keys[2]][1] == b'{"i": 50}'
    assert len(list(mcap_io.read_messages(p))) == 808


def test_write_rig_time_logs_at_t(tmp_path):
    p = tmp_path / "r.mcap"
    st = m.Status(service="x", t=None, wall_time=0.0, rate_hz=0.0, lateness_ms=0.0, drops=0)
    with mcap_io.McapWriter(p) as w:
        w.write_rig_time([("swingsafe/sim0/sensors/imu", _imu(0.25)), ("swingsafe/sim0/status/x", st),
                          ("swingsafe/sim0/sensors/imu", _imu(-1.0))], 7)
        w.write_many([("swingsafe/sim0/sensors/imu", _imu(0.5), 500)])
        assert w.messages == 4 and w.counts == {"swingsafe/sim0/sensors/imu": 3, "swingsafe/sim0/status/x": 1}
    with open(p, "rb") as fh:   # file order, not the reader's log-time order
        out = [(c.topic[15:], msg.log_time) for _, c, msg in make_reader(fh).iter_messages(log_time_order=False)]
    assert out == [("sensors/imu", 250_000_000), ("status/x", 7), ("sensors/imu", 0), ("sensors/imu", 500)]


def test_failed_encode_leaves_no_partial_record(tmp_path):
    p = tmp_path / "e.mcap"
    with mcap_io.McapWriter(p) as w:
        w.write("swingsafe/sim0/sensors/imu", _imu(0.0), 0)
        with pytest.raises((TypeError, NotImplementedError)):
            w.write("other/x", {"bad": object()}, 1)
        w.write("swingsafe/sim0/sensors/imu", _imu(0.002), 2)
    assert [lt for *_, lt in mcap_io.read_messages(p)] == [0, 2] and mcap_io.summary_ok(p)
