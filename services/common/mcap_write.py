"""Writing SwingSafe recordings through the ``mcap`` library's Writer (recordings/README.md).

* one **channel per key expression**, message encoding ``json``, payloads as they travel on the bus;
* one **schema per type**, encoding ``jsonschema`` (:func:`schema_type`): the topic map's types,
  ``recorder/state`` and ``recorder/control``, the Foxglove types of the ``viz/*`` channels, and
  ``swingsafe.RawJson`` for any other key, so every channel has a schema (Lichtblick refuses id 0);
* **Foxglove views** written beside the data at write time (:class:`FoxgloveViews`): the leg as a
  ``foxglove.SceneUpdate`` and a ``foxglove.FrameTransforms`` at 50 Hz of rig time, gait events and
  trips as ``foxglove.Log``, measured against planned joints at 100 Hz; the 3-D and Log panels show
  them with no layout work;
* chunks closed at ``chunk_size`` bytes, or by :meth:`McapWriter.flush` (the recorder's loss bound).

The records (header, schemas, channels, chunks, message indexes, statistics, summary, footer) are
the library's; this module only decides what goes in.
"""
from __future__ import annotations

import math
import os
import struct
import threading
import time
from pathlib import Path
from typing import Any, Iterable

import mcap.writer as _mcap_writer
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from schemas import foxglove as fg
from schemas import messages as m
from schemas.export import schema_name, schema_text
from schemas.topics import split_key, type_for
from services.common.codec import ENCODER

PROFILE = "swingsafe"
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE,
               "none": CompressionType.NONE, "": CompressionType.NONE}
VIZ_SCENE, VIZ_TF, VIZ_LOG, VIZ_JOINTS = "viz/leg", "viz/tf", "viz/log", "viz/joints"
_EXTRA_TYPES = {"recorder/state": m.RecorderState, "recorder/control": m.ParamSet,
                VIZ_SCENE: fg.SceneUpdate, VIZ_TF: fg.FrameTransforms, VIZ_LOG: fg.Log, VIZ_JOINTS: fg.VizJoints}
_ENCODE = ENCODER.encode
_INF = float("inf")
_BYTES = (bytes, bytearray, memoryview)


class _ZstdAtLevel:
    """Stands in for the ``zstandard`` module inside ``mcap.writer``.

    The library's Writer compresses each chunk with ``zstandard.compress(data)``, zstandard's default
    level 3, and takes no level.  On SwingSafe sessions level 3 is both slower and larger than level
    1 (bench/bench_mcap.py: 47 against 41 MB a minute, 17 against 7 ms of CPU a second of rig time),
    so the writer sets the level here before each call into the library; every other name is
    zstandard's.  Writers of different levels in different threads may swap levels at a chunk's
    edge: the file is then as valid, only compressed at the other level."""

    def __init__(self, module):
        self._module = module
        self.level = 3
        self._compressors: dict[int, Any] = {}

    def compress(self, data, level: int | None = None):
        lv = self.level if level is None else level
        c = self._compressors.get(lv)
        if c is None:
            c = self._compressors[lv] = self._module.ZstdCompressor(level=lv)
        return c.compress(data)

    def __getattr__(self, name):
        return getattr(self._module, name)


if getattr(_mcap_writer, "zstandard", None) is not None and not isinstance(_mcap_writer.zstandard, _ZstdAtLevel):
    _mcap_writer.zstandard = _ZstdAtLevel(_mcap_writer.zstandard)
_ZSTD = _mcap_writer.zstandard if _mcap_writer.zstandard is not None else _ZstdAtLevel(None)  # level unused


_MSG_HEAD = struct.Struct("<BQHIQQ")    # Message record: opcode 0x05, length, channel, sequence, log, publish
_OP_MESSAGE = 0x05
_OP_MESSAGE_INDEX = 0x07


class _FastIndex(MessageIndex):
    """The library's MessageIndex, written in one pack (its ``write`` is two calls per message)."""

    def write(self, stream) -> None:
        n = len(self.records)
        stream.write(struct.pack(f"<BQHI{2 * n}Q", _OP_MESSAGE_INDEX, 6 + 16 * n, self.channel_id, 16 * n,
                                 *[x for r in self.records for x in r]))


class _FastAdd:
    """The library Writer's ``add_message`` for a chunked file, in one ``struct.pack``.

    The library builds a ``Message`` object and writes it field by field (about two thirds of the
    recorder's CPU at 400 messages a second); this writes the same bytes into the Writer's own
    chunk builder, with the same statistics and message indexes, and lets the Writer close the
    chunk as before.  ``tests/common/test_mcap_write.py`` checks that both give byte-identical
    files.  If the library's internals are not the ones this was written against, :meth:`make`
    returns None and the public ``add_message`` is used.
    """

    __slots__ = ("stats", "cb", "rw", "maybe_finalize", "chunk_size")

    @classmethod
    def make(cls, w: Writer, chunk_size: int) -> "_FastAdd | None":
        try:
            f = cls()
            f.stats = w._Writer__statistics
            f.cb = w._Writer__chunk_builder
            f.maybe_finalize = w._Writer__maybe_finalize_chunk
            f.rw = f.cb.record_writer
            f.rw._buffer.tell()
            _ = f.stats.channel_message_counts.default_factory      # a defaultdict(int), as written against
            _ = (f.cb.message_indices, f.cb.num_messages, f.cb.message_start_time, f.cb.message_end_time,
                 f.stats.message_count, f.stats.message_start_time, f.stats.message_end_time)
        except AttributeError:
            return None
        f.chunk_size = chunk_size
        return f

    def add(self, cid: int, lt: int, data: bytes, pt: int, seq: int) -> None:
        st = self.stats
        if st.message_count == 0 or lt < st.message_start_time:
            st.message_start_time = lt
        if lt > st.message_end_time:
            st.message_end_time = lt
        st.channel_message_counts[cid] += 1
        st.message_count += 1
        cb = self.cb
        if cb.num_messages == 0 or lt < cb.message_start_time:
            cb.message_start_time = lt
        if lt > cb.message_end_time:
            cb.message_end_time = lt
        buf = self.rw._buffer          # the builder swaps its buffer at each chunk's end
        off = buf.tell()
        mi = cb.message_indices.get(cid)
        if mi is None:
            mi = cb.message_indices[cid] = _FastIndex(channel_id=cid, records=[])
        mi.records.append((lt, off))
        cb.num_messages += 1
        buf.write(_MSG_HEAD.pack(_OP_MESSAGE, 22 + len(data), cid, seq, lt, pt))
        buf.write(data)
        if buf.tell() > self.chunk_size:
            self.maybe_finalize()


def topic_type(key_expr: str) -> type | None:
    """The Struct a key expression carries in the topic map, or None outside it."""
    try:
        return type_for(split_key(key_expr)[1])
    except (KeyError, ValueError):
        return None


def schema_type(key_expr: str) -> type:
    """The type whose JSON Schema a channel gets: the topic map's, else a known extra, else RawJson."""
    tp = topic_type(key_expr)
    if tp is not None:
        return tp
    try:
        name = split_key(key_expr)[1]
    except ValueError:
        return m.RawJson
    return _EXTRA_TYPES.get(name, m.RawJson)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("mcap")
    except Exception:  # noqa: BLE001
        return "?"


class McapWriter:
    """Writes one recording.  Thread safe (the recorder's bus callbacks come from several threads).

    ``chunk_size`` bytes (uncompressed) closes a chunk; :meth:`flush` closes the current chunk and
    hands it to the OS, so a process kill loses only what was written after the last flush.  With
    ``flush_interval_s`` the writer flushes by itself when a write finds the last flush older than
    that (monotonic clock).  ``foxglove``: also write the ``viz/*`` channels (:class:`FoxgloveViews`).
    """

    def __init__(self, path: str | os.PathLike, *, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = 1 << 20, compression: str | None = "zstd",
                 flush_interval_s: float | None = None, profile: str = PROFILE, foxglove: bool = True,
                 zstd_level: int = 1, fast: bool = True):
        if compression not in COMPRESSION:
            raise ValueError(f"compression {compression!r}: expected zstd, lz4 or None")
        if not 1 <= int(zstd_level) <= 22:
            raise ValueError(f"zstd_level {zstd_level}: expected 1..22")
        self.zstd_level = int(zstd_level)
        self.path = Path(path)
        self.chunk_size = int(chunk_size)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=self.chunk_size, compression=COMPRESSION[compression])
        self._w.start(profile=profile, library=f"swingsafe mcap_write (mcap {_version()})")
        fa = _FastAdd.make(self._w, self.chunk_size) if fast else None
        self._add_message = fa.add if fa is not None else self._w.add_message
        self._fh.flush()    # the header is on disk at once: even an empty crashed file is MCAP
        self._lock = threading.Lock()
        self._closed = False
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._n = 0               # messages written
        self._flushed = 0         # messages handed to the OS
        self._views = FoxgloveViews() if foxglove else None
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # ------------------------------------------------------------ writing
    def _channel(self, key_expr: str) -> int:
        tp = schema_type(key_expr)
        sid = self._schemas.get(tp)
        _ZSTD.level = self.zstd_level     # registering may end a chunk too
        if sid is None:
            sid = self._schemas[tp] = self._w.register_schema(schema_name(tp), "jsonschema", schema_text(tp).encode())
        cid = self._channels[key_expr] = self._w.register_channel(key_expr, "json", sid)
        self._seq[key_expr] = 0
        return cid

    def _add(self, key_expr: str, msg: Any, lt: int, pt: int) -> None:
        if self._views is not None and "/viz/" in key_expr:
            return      # a copied recording's views: this writer derives its own from the data (no doubles)
        cid = self._channels.get(key_expr) or self._channel(key_expr)
        data = bytes(msg) if isinstance(msg, _BYTES) else _ENCODE(msg)
        seq = self._seq[key_expr]
        self._seq[key_expr] = seq + 1
        _ZSTD.level = self.zstd_level
        self._add_message(cid, lt, data, pt, seq & 0xFFFFFFFF)
        self._n += 1
        if self._views is not None:
            for k, view in self._views.see(key_expr, msg, lt):
                self._put(k, view, lt)

    def _put(self, key_expr: str, view: Any, lt: int) -> None:
        """A view of this writer's own (no views of views)."""
        cid = self._channels.get(key_expr) or self._channel(key_expr)
        seq = self._seq[key_expr]
        self._seq[key_expr] = seq + 1
        self._add_message(cid, lt, _ENCODE(view), lt, seq & 0xFFFFFFFF)
        self._n += 1

    def write(self, key_expr: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one message: a msgspec Struct (or anything msgspec encodes) or JSON bytes as received."""
        lt = int(log_time_ns)
        with self._lock:
            self._check_open()
            self._add(key_expr, msg, lt, lt if publish_time_ns is None else int(publish_time_ns))
            self._after_write()

    def write_many(self, items: Iterable[tuple[str, Any, int]]) -> None:
        """Write ``(key_expr, msg, log_time_ns)`` items in order (publish time = log time)."""
        with self._lock:
            self._check_open()
            for k, msg, lt in items:
                lt = int(lt)
                self._add(k, msg, lt, lt)
            self._after_write()

    def write_rig_time(self, items: Iterable[tuple[str, Any]], fallback_ns: int) -> None:
        """Batch sessions: write ``(key_expr, msg)`` items logged at their rig time ``msg.t`` (ns; at
        ``fallback_ns`` when the message has no finite ``t``)."""
        fallback_ns = int(fallback_ns)
        with self._lock:
            self._check_open()
            for key_expr, msg in items:
                t = getattr(msg, "t", None)
                if t.__class__ is float and -_INF < t < _INF:
                    ns = max(0, round(t * 1e9))
                else:
                    ns = fallback_ns
                self._add(key_expr, msg, ns, ns)
            self._after_write()

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")

    def _after_write(self) -> None:
        if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._flush_locked()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values are stringified (MCAP metadata is str → str)."""
        with self._lock:
            self._check_open()
            _ZSTD.level = self.zstd_level
            self._w.add_metadata(name, {str(k): v if isinstance(v, str) else str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (no fsync: a process kill keeps it)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def flush_if_due(self) -> bool:
        """Flush when messages are waiting and the last flush is ``flush_interval_s`` old (quiet-bus path)."""
        with self._lock:
            if self._closed or not self.unflushed or self.flush_interval_s is None:
                return False
            if time.monotonic() - self._last_flush < self.flush_interval_s:
                return False
            self._flush_locked()
            return True

    def _flush_locked(self) -> None:
        _ZSTD.level = self.zstd_level
        self._w.flush()         # the library ends the open chunk and flushes the stream
        self._last_flush = time.monotonic()
        self._flushed = self._n

    @property
    def messages(self) -> int:
        """Messages written so far (the ``viz/*`` views included)."""
        return self._n

    @property
    def unflushed(self) -> int:
        """Messages written since the last flush (lost if the process is killed now)."""
        return self._n - self._flushed

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per key expression."""
        return dict(self._seq)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the file: last chunk, summary (schemas, channels, statistics, indexes) and footer."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                _ZSTD.level = self.zstd_level
                self._w.finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
            finally:
                self._fh.close()

    def __enter__(self) -> "McapWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- Foxglove views
_DEC: dict[type, Any] = {}


class _TOnly(m.Msg):
    t: float | None = None


class _J(m.Msg):   # the encoder fields of a SensorFrame
    t: float
    knee_deg: float
    ankle_deg: float


class _JBatch(m.Msg):
    frames: list[_J]


_LEG_TYPES = {"truth/leg": m.TruthLeg, "truth/batch": m.TruthBatch, "estimate/leg": m.EstimateLeg,
              "estimate/batch": m.EstimateBatch}


def _decode(tp: type, data) -> Any:
    import msgspec

    d = _DEC.get(tp)
    if d is None:
        d = _DEC[tp] = msgspec.json.Decoder(tp)
    try:
        return d.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


_HEAD = b'{"t":'


def _head_t(data) -> float | None:
    """A payload's ``t`` without parsing the rest: the publishers' JSON starts with it (msgspec
    writes fields in order).  Any other layout is decoded."""
    if data[:5] == _HEAD:
        j = data.find(b",", 5)
        if j > 5:
            try:
                return float(data[5:j])
            except ValueError:
                pass
    head = _decode(_TOnly, data)
    return None if head is None else head.t


def _newest(data, tp):
    """A batch payload's newest sample decoded alone (its list's last item, which starts with
    ``{"t":``), or None when the payload is not laid out so: the caller then decodes it whole."""
    if data[-2:] != b"]}":
        return None
    i = data.rfind(_HEAD)
    return _decode(tp, data[i:-2]) if i > 0 else None


def _r4(x: float) -> float:
    # a view, not the data: 0.1 mm is finer than anything the 3-D panel can show (schemas.resolution.rnd)
    return round(x * 10000) / 10000 if x - x == 0.0 else x


def _p(v) -> fg.Point3:
    return fg.Point3(x=_r4(v[0]), y=_r4(v[1]), z=_r4(v[2]))


_BONE = fg.Color(r=0.85, g=0.85, b=0.9, a=1.0)
_JOINT = fg.Color(r=0.2, g=0.6, b=1.0, a=1.0)
_TRIP = fg.Color(r=1.0, g=0.15, b=0.1, a=0.9)
_GROUND = fg.Color(r=0.5, g=0.5, b=0.5, a=0.6)


class FoxgloveViews:
    """Foxglove messages derived from the leg's pose, its gait events and its trips, at write time.

    The leg comes from ``truth/leg`` (the simulator's world frame) when a recording has it, else from
    ``estimate/leg`` (the estimator's step frame); batches are looked into for their newest sample.
    One scene and one transform (frame ``hip`` following the hip, for the 3-D panel to follow) per
    ``period_s`` of rig time (50 Hz), the joints per ``joints_period_s`` (100 Hz, one per batch):
    never the 1 kHz path.
    """

    WATCHED = frozenset({"plan/trajectory", "sensors/batch", "truth/leg", "truth/batch", "estimate/leg",
                         "estimate/batch", "truth/trips", "gait/events"})

    def __init__(self, period_s: float = 0.02, joints_period_s: float = 0.01):
        self.period_s = period_s
        self.joints_period_s = joints_period_s
        self._next: dict[str, float] = {}      # rig → rig time of the next scene
        self._next_j: dict[str, float] = {}    # rig → rig time of the next joints message
        self._truth: set[str] = set()          # rigs whose pose comes from truth
        self._plan: dict[str, Any] = {}        # rig → newest plan/trajectory
        self._keys: dict[str, tuple[str, str] | None] = {}   # key → (rig, name) when watched

    def see(self, key: str, msg: Any, lt: int) -> list[tuple[str, Any]]:
        rn = self._keys.get(key, False)
        if rn is False:     # first sight of this key: watched or not, once
            try:
                rn = split_key(key)
            except ValueError:
                rn = None
            self._keys[key] = rn = rn if rn is not None and rn[1] in self.WATCHED else None
        if rn is None:
            return []
        rig, name = rn
        if name == "plan/trajectory":
            pl = _decode(m.PlanTrajectory, msg) if isinstance(msg, _BYTES) else msg
            if pl is not None:
                self._plan[rig] = pl
            return []
        if name == "sensors/batch":
            due_j = self._next_j.get(rig, -_INF)
            if isinstance(msg, _BYTES):     # t first, then only the newest frame's encoder fields
                t = _head_t(msg)
                if t is None or t + 1e-6 < due_j:
                    return []
                j = _newest(msg, _J)
                if j is None:
                    b = _decode(_JBatch, msg)
                    j = b.frames[-1] if b is not None and b.frames else None
            else:
                j = msg.frames[-1] if msg.frames else None
            if j is None or j.t + 1e-6 < due_j:
                return []
            self._next_j[rig] = j.t + self.joints_period_s
            v = fg.VizJoints(t=j.t, knee_deg=j.knee_deg, ankle_deg=j.ankle_deg)
            pl = self._plan.get(rig)
            if pl is not None:
                s_now = pl.swing_time + (j.t - pl.t)
                v.knee_plan_deg, v.ankle_plan_deg = _spline_at(pl.knee, s_now), _spline_at(pl.ankle, s_now)
                if v.knee_plan_deg is not None:
                    v.swing, v.controller = pl.swing, pl.controller
            return [(_viz(rig, VIZ_JOINTS), v)]
        if name in ("truth/leg", "truth/batch", "estimate/leg", "estimate/batch"):
            truth = name.startswith("truth/")
            if truth:
                self._truth.add(rig)
            elif rig in self._truth:
                return []
            due = self._next.get(rig, -_INF)
            batch = name.endswith("/batch")
            if isinstance(msg, _BYTES):
                t = _head_t(msg)       # t alone first: most samples are not due (cheap)
                if t is None or t + 1e-6 < due:
                    return []
                leg = _newest(msg, _LEG_TYPES[name[:-6] + "/leg"]) if batch else None
                if leg is None:
                    msg = _decode(_LEG_TYPES[name], msg)
                    leg = msg.samples[-1] if batch and msg is not None and msg.samples else msg
            else:
                leg = msg.samples[-1] if batch and msg.samples else msg
            if leg is None or not math.isfinite(leg.t) or leg.t + 1e-6 < due:    # 1 µs: float sums of 1 ms
                return []
            self._next[rig] = leg.t + self.period_s
            return self._leg(rig, leg, lt, "world" if truth else "step")
        if name == "truth/trips":
            tr = _decode(m.TruthTrip, msg) if isinstance(msg, _BYTES) else msg
            if tr is None:
                return []
            text = (f"TRIP {tr.kind} ({tr.point}) in swing {tr.swing}, {tr.controller}, "
                    f"impulse {tr.impulse_ns:.3f} N·s at t = {tr.t:.3f} s")
            ts = fg.stamp(lt)
            scene = fg.SceneUpdate(entities=[fg.SceneEntity(
                timestamp=ts, frame_id="world", id=f"trip-{tr.swing}-{lt}", lifetime=fg.Time(sec=1),
                spheres=[fg.SpherePrimitive(pose=fg.Pose(position=fg.Vector3(**_xyz(tr.position))),
                                            size=fg.Vector3(x=0.05, y=0.05, z=0.05), color=_TRIP)])])
            return [(_viz(rig, VIZ_SCENE), scene),
                    (_viz(rig, VIZ_LOG), fg.Log(timestamp=ts, level=fg.LOG_WARNING, message=text, name="truth/trips"))]
        if name == "gait/events":
            ev = _decode(m.GaitEvent, msg) if isinstance(msg, _BYTES) else msg
            if ev is None:
                return []
            return [(_viz(rig, VIZ_LOG), fg.Log(timestamp=fg.stamp(lt), level=fg.LOG_INFO, name="gait/events",
                                                message=f"{ev.kind} (swing {ev.swing}, {ev.controller}) at "
                                                        f"t = {ev.t:.3f} s"))]
        return []

    def _leg(self, rig: str, leg, lt: int, frame: str) -> list[tuple[str, Any]]:
        ts = fg.stamp(lt)
        pts = [leg.hip, leg.knee, leg.ankle, leg.heel, leg.toe, leg.ankle]
        hip = leg.hip
        ent = fg.SceneEntity(
            timestamp=ts, frame_id=frame, id="leg",
            lines=[fg.LinePrimitive(type=0, thickness=0.025, points=[_p(v) for v in pts], color=_BONE),
                   fg.LinePrimitive(type=0, thickness=0.005, color=_GROUND, points=[
                       fg.Point3(x=round(hip[0] - 1.0, 2), y=0.0, z=0.0),
                       fg.Point3(x=round(hip[0] + 1.0, 2), y=0.0, z=0.0)])],
            spheres=[fg.SpherePrimitive(pose=fg.Pose(position=fg.Vector3(**_xyz(v))),
                                        size=fg.Vector3(x=0.04, y=0.04, z=0.04), color=_JOINT)
                     for v in (leg.hip, leg.knee, leg.ankle)],
            texts=[fg.TextPrimitive(pose=fg.Pose(position=fg.Vector3(**_xyz([hip[0], hip[1], hip[2] + 0.15]))),
                                    text=f"{getattr(leg, 'phase', '')} swing {getattr(leg, 'swing', '')} "
                                         f"{getattr(leg, 'controller', '')}".strip(), font_size=0.05)])
        tf = fg.FrameTransforms(transforms=[fg.FrameTransform(
            timestamp=ts, parent_frame_id=frame, child_frame_id="hip", translation=fg.Vector3(**_xyz(hip)))])
        return [(_viz(rig, VIZ_SCENE), fg.SceneUpdate(entities=[ent])), (_viz(rig, VIZ_TF), tf)]


def _spline_at(sp, s: float) -> float | None:
    """A plan's piecewise quintic at swing time ``s`` (None outside its knots): the form of
    :class:`schemas.messages.Spline`."""
    k = sp.knots_s
    if not sp.coeffs or len(k) < 2 or not (k[0] <= s <= k[-1]):
        return None
    i = min(max(0, next((j for j in range(len(k) - 1) if s < k[j + 1]), len(k) - 2)), len(sp.coeffs) - 1)
    h = k[i + 1] - k[i]
    tau = (s - k[i]) / h if h > 0 else 0.0
    c = sp.coeffs[i]
    return _r4(((((c[5] * tau + c[4]) * tau + c[3]) * tau + c[2]) * tau + c[1]) * tau + c[0])


def _xyz(v) -> dict:
    return {"x": _r4(v[0]), "y": _r4(v[1]), "z": _r4(v[2])}


_VIZ_KEYS: dict[tuple[str, str], str] = {}


def _viz(rig: str, name: str) -> str:
    k = _VIZ_KEYS.get((rig, name))
    if k is None:
        from schemas.topics import key

        k = _VIZ_KEYS[(rig, name)] = key(rig, name)
    return k


__all__ = ["McapWriter", "FoxgloveViews", "PROFILE", "COMPRESSION", "schema_type", "topic_type"]
