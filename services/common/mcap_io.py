"""MCAP recordings of SwingSafe sessions: one writer, one reader (recordings/README.md).

Format
------
* one **channel per key expression** (``swingsafe/{rig}/{group}/{name}``; the MCAP topic *is* the key),
  message encoding ``json``;
* one **schema per message type**, encoding ``jsonschema``, name ``swingsafe.<Type>``
  (:func:`schemas.export.schema_name`), data :func:`schemas.export.schema_text`; a key outside the
  topic map gets a channel with no schema (schema id 0), still JSON;
* session information in **metadata records** (``add_metadata(name, {str: str})``);
* **log time** is nanoseconds: rig time ``t`` × 1e9 for batch sessions (``simulate``, ``experiment``),
  receive wall time (ns since the epoch) for live recordings, where the rig ``t`` stays inside the JSON.
  Publish time defaults to the log time.

Foxglove opens these files as they are (JSON + jsonschema is its native pairing).

Reading is crash tolerant: :func:`read_messages` streams the records itself (it never needs the
summary or the index), so a file cut short by a crash reads up to its last complete chunk.  Each
chunk's messages are sorted by log time and files are merged by log time.  A payload that does not
decode into its topic's Struct is counted in :class:`ReadStats` and skipped, never raised.
"""
from __future__ import annotations

import heapq
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
import struct
import zlib
from struct import error as struct_error
from typing import Any, Iterable, Iterator

import msgspec
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from schemas.export import schema_name, schema_text
from schemas.topics import split_key, type_for
from services.common.errors import UserError

PROFILE = "swingsafe"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE,
                "none": CompressionType.NONE, "": CompressionType.NONE}


from services.common.codec import ENCODER as _ENCODER  # noqa: E402  (one encoder for wire and file)


def topic_type(key_expr: str) -> type | None:
    """The Struct a key expression carries, or None when it is outside the topic map."""
    try:
        return type_for(split_key(key_expr)[1])
    except (KeyError, ValueError):
        return None


def _split(key_expr: str) -> tuple[str, str]:
    try:
        return split_key(key_expr)
    except ValueError:
        return "", key_expr


class McapWriter:
    """Writes one recording.  Thread safe (the recorder's bus callbacks come from several threads).

    ``chunk_size`` bytes (uncompressed) closes a chunk; :meth:`flush` closes the current chunk and
    pushes it to the OS, so a process kill loses only messages written after the last flush.  With
    ``flush_interval_s`` the writer flushes by itself when a write finds the last flush older than
    that (monotonic clock); the recorder also flushes on its heartbeat, so a quiet bus loses nothing.
    """

    def __init__(self, path: str | os.PathLike, *, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = 1 << 20, compression: str | None = "zstd",
                 flush_interval_s: float | None = None, profile: str = PROFILE):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression {compression!r}: expected zstd, lz4 or None")
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._w.start(profile=profile, library="swingsafe mcap_io")
        self._fh.flush()  # the header is on disk at once: even an empty crashed file is MCAP
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._closed = False
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.counts: dict[str, int] = {}
        self.messages = 0
        self._unflushed = 0
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # ------------------------------------------------------------ writing
    def _channel(self, key_expr: str) -> int:
        cid = self._channels.get(key_expr)
        if cid is None:
            tp = topic_type(key_expr)
            sid = 0
            if tp is not None:
                sid = self._schemas.get(tp, 0)
                if not sid:
                    sid = self._w.register_schema(schema_name(tp), "jsonschema", schema_text(tp).encode())
                    self._schemas[tp] = sid
            cid = self._w.register_channel(key_expr, "json", sid)
            self._channels[key_expr] = cid
        return cid

    def write(self, key_expr: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one message: a msgspec Struct (or anything msgspec encodes) or JSON bytes as received."""
        data = msg if isinstance(msg, (bytes, bytearray, memoryview)) else _ENCODER.encode(msg)
        log_time_ns = int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: writer is closed")
            cid = self._channel(key_expr)
            seq = self.counts.get(key_expr, 0)
            self._w.add_message(cid, log_time_ns, bytes(data),
                                log_time_ns if publish_time_ns is None else int(publish_time_ns), sequence=seq)
            self.counts[key_expr] = seq + 1
            self.messages += 1
            self._unflushed += 1
            if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values are stringified (MCAP metadata is str → str)."""
        with self._lock:
            self._w.add_metadata(name, {str(k): v if isinstance(v, str) else str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (no fsync: a process kill keeps it)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def flush_if_due(self) -> bool:
        """Flush when messages are waiting and the last flush is ``flush_interval_s`` old (quiet-bus path)."""
        with self._lock:
            if self._closed or not self._unflushed or self.flush_interval_s is None:
                return False
            if time.monotonic() - self._last_flush < self.flush_interval_s:
                return False
            self._flush_locked()
            return True

    @property
    def unflushed(self) -> int:
        """Messages written since the last flush (lost if the process is killed now)."""
        return self._unflushed

    def _flush_locked(self) -> None:
        self._w.flush()
        self._fh.flush()
        self._last_flush = time.monotonic()
        self._unflushed = 0

    def close(self) -> None:
        """Finish the file: last chunk, summary (schemas, channels, statistics, indexes) and footer."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._w.finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
            finally:
                self._fh.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "McapWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------- reading
@dataclass
class ReadStats:
    """What a read met besides good messages."""
    messages: int = 0
    undecodable: dict[str, int] = field(default_factory=dict)   # per key expression
    truncated: list[str] = field(default_factory=list)          # files that ended without a footer
    errors: list[str] = field(default_factory=list)             # one line per truncation / damage

    @property
    def undecodable_total(self) -> int:
        return sum(self.undecodable.values())


def _open(path: str | os.PathLike):
    p = Path(path)
    try:
        fh = open(p, "rb")
    except FileNotFoundError:
        raise UserError(f"{p}: no such recording") from None
    except IsADirectoryError:
        raise UserError(f"{p}: is a directory, not an MCAP recording") from None
    except OSError as e:
        raise UserError(f"{p}: cannot open: {e.strerror}") from None
    head = fh.read(8)
    if head != b"\x89MCAP0\r\n":
        fh.close()
        raise UserError(f"{p}: not an MCAP file (bad magic)")
    fh.seek(0)
    return fh


def iter_records(path: str | os.PathLike, stats: ReadStats | None = None, emit_chunks: bool = True) -> Iterator[Any]:
    """Every record of a file in stream order, stopping quietly (noted in ``stats``) where it is cut short.

    Raises :class:`UserError` if the file is missing or is not MCAP.  With ``emit_chunks`` chunks come
    whole (a chunk that does not decompress or fails its CRC ends the read, like a truncation).
    """
    p = Path(path)
    with _open(p) as fh:
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=1 << 31)
        footer = False
        try:
            for rec in reader.records:
                if isinstance(rec, Footer):
                    footer = True
                if isinstance(rec, Chunk) and not emit_chunks:
                    for r in breakup_chunk(rec, validate_crc=True):
                        yield r
                else:
                    yield rec
        except (McapError, EOFError, ValueError, struct_error, OSError, MemoryError) as e:
            if stats is not None:
                stats.truncated.append(str(p))
                stats.errors.append(f"{p}: cut short or damaged after the last complete record ({type(e).__name__})")
            return
        if not footer and stats is not None:
            stats.truncated.append(str(p))


def _decoder(tp: type) -> msgspec.json.Decoder:
    d = _DECODERS.get(tp)
    if d is None:
        d = _DECODERS[tp] = msgspec.json.Decoder(tp)
    return d


_DECODERS: dict[type, msgspec.json.Decoder] = {}
_ANY = msgspec.json.Decoder()


# ---------------------------------------------------------------- fast record scanner
# The mcap package parses every record into an object (several Python calls per message); reading a
# session that way costs ~100 µs/message.  This scanner walks the records with struct.unpack_from on
# the decompressed chunk bytes.  It reads only what the analysis needs (schemas are not needed:
# the type comes from the topic map) and stops, like the stream reader, where the file is cut short.
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER, _OP_METADATA = 0x03, 0x04, 0x05, 0x06, 0x02, 0x0C


class _Cut(Exception):
    """The data ends inside a record."""


def _str(buf, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    if off + n > len(buf):
        raise _Cut
    return bytes(buf[off:off + n]).decode("utf-8", "replace"), off + n


def _channel(body) -> tuple[int, str, str, int]:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, off = _str(body, 4)
    enc, off = _str(body, off)
    return cid, topic, enc, sid


def _schema(body) -> tuple[int, str]:
    (sid,) = _U16.unpack_from(body, 0)
    name, _ = _str(body, 2)
    return sid, name


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _metadata(body) -> tuple[str, dict[str, str]]:
    name, off = _str(body, 0)
    (n,) = _U32.unpack_from(body, off)
    off += 4
    stop = off + n
    out = {}
    while off < stop:
        k, off = _str(body, off)
        v, off = _str(body, off)
        out[k] = v
    return name, out


def _scan(path: Path, stats: ReadStats, want_metadata: bool = False, want_chunks: bool = True) -> Iterator[tuple]:
    """("channel", id, topic, encoding) | ("messages", [(channel, log_time, data), ...]) |
    ("metadata", name, {str: str}) in file order."""
    import mmap

    with _open(path) as fh:
        try:
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:  # empty file after the magic check cannot happen; keep it safe
            return
        with mm:
            buf = memoryview(mm)
            end = len(buf)
            off = 8
            complete = False
            try:
                while off + 9 <= end:
                    op, length = _REC.unpack_from(buf, off)
                    body_at = off + 9
                    if body_at + length > end:
                        raise _Cut
                    if op == _OP_CHANNEL:
                        yield ("channel", *_channel(buf[body_at:body_at + length]))
                    elif op == _OP_SCHEMA:
                        yield ("schema", *_schema(buf[body_at:body_at + length]))
                    elif op == _OP_CHUNK and want_chunks:
                        _s, _e, usize, crc = _CHUNK.unpack_from(buf, body_at)
                        comp, o = _str(buf, body_at + 28)
                        (rlen,) = _U64.unpack_from(buf, o)
                        o += 8
                        if o + rlen > body_at + length:
                            raise _Cut
                        try:
                            data = _decompress(comp, bytes(buf[o:o + rlen]), usize)
                            if crc and zlib.crc32(data) != crc:
                                raise ValueError("chunk CRC mismatch")
                        except Exception as e:  # noqa: BLE001 - a damaged chunk is skipped, the rest is read
                            stats.errors.append(f"{path}: a damaged chunk was skipped ({type(e).__name__})")
                        else:
                            yield from _chunk_records(data, path, stats)
                    elif op == _OP_MESSAGE:
                        cid, _seq, lt, _pt = _MSG.unpack_from(buf, body_at)
                        yield ("messages", [(cid, lt, bytes(buf[body_at + 22:body_at + length]))])
                    elif op == _OP_METADATA and want_metadata:
                        yield ("metadata", *_metadata(buf[body_at:body_at + length]))
                    elif op == _OP_FOOTER:
                        complete = True
                        break
                    off = body_at + length
            except (_Cut, struct_error):
                stats.errors.append(f"{path}: cut short after the last complete record")
            finally:
                del buf
            if not complete:
                stats.truncated.append(str(path))


def _chunk_records(data: bytes, path, stats: ReadStats) -> Iterator[tuple]:
    msgs = []
    off, end = 0, len(data)
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    try:
        while off + 9 <= end:
            op, length = unpack_rec(data, off)
            b = off + 9
            if op == _OP_MESSAGE:
                cid, _seq, lt, _pt = unpack_msg(data, b)
                msgs.append((cid, lt, data[b + 22:b + length]))
            elif op == _OP_CHANNEL or op == _OP_SCHEMA:
                if msgs:
                    yield ("messages", msgs)
                    msgs = []
                body = memoryview(data)[b:b + length]
                yield ("channel", *_channel(body)) if op == _OP_CHANNEL else ("schema", *_schema(body))
            off = b + length
    except (_Cut, struct_error):
        stats.errors.append(f"{path}: a damaged chunk was cut short")
    if msgs:
        yield ("messages", msgs)


def _file_messages(path, topics: set[str] | None, decode: bool, stats: ReadStats) -> Iterator[tuple]:
    """(log_time, seq, rig, topic, msg) of one file, sorted by log time within each chunk."""
    channels: dict[int, tuple[str, str, str, Any, bool]] = {}   # id → key, rig, topic, decoder, wanted
    prefixes = tuple(t[:-1] for t in topics if t.endswith("*")) if topics else ()
    n = 0
    undec = stats.undecodable
    errors = (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError)
    for item in _scan(Path(path), stats):
        if item[0] == "schema":
            continue
        if item[0] == "channel":
            _, cid, key, enc, _sid = item
            rig, topic = _split(key)
            w = topics is None or key in topics or topic in topics or any(
                key.startswith(p) or topic.startswith(p) for p in prefixes)
            tp = topic_type(key) if enc == "json" else None
            channels[cid] = (key, rig, topic, _decoder(tp) if tp is not None else _ANY, w)
            continue
        batch = []
        for cid, lt, data in item[1]:
            ch = channels.get(cid)
            if ch is None or not ch[4]:
                continue
            if decode:
                try:
                    obj = ch[3].decode(data)
                except errors:
                    undec[ch[0]] = undec.get(ch[0], 0) + 1
                    continue
            else:
                obj = bytes(data)
            batch.append((lt, n, ch[1], ch[2], obj))
            n += 1
        if len(batch) > 1:
            batch.sort(key=lambda x: (x[0], x[1]))
        yield from batch


def read_messages(paths: str | os.PathLike | Iterable[str | os.PathLike], topics: Iterable[str] | None = None,
                  decode: bool = True, stats: ReadStats | None = None) -> Iterator[tuple[str, str, Any, int]]:
    """``(rig, topic_name, msg, log_time_ns)`` from one or more recordings, in log-time order.

    ``topics``: topic names (``sensors/imu``) or full key expressions to keep (default: all); an
    entry ending in ``*`` keeps every name or key with that prefix (``status/*``).
    ``decode``: msgspec Structs of the topic map (a plain JSON value for a key outside it); with
    ``decode=False`` the raw JSON bytes.  Keys that are not ``swingsafe/...`` come with rig ``""``
    and the whole key as topic name.  Undecodable payloads and truncations are noted in ``stats``.
    A missing or non-MCAP file raises :class:`UserError` before anything is yielded.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    for p in paths:  # fail fast, before yielding anything
        _open(p).close()
    st = stats if stats is not None else ReadStats()
    tset = set(topics) if topics is not None else None
    gens = [((lt, i, s, rig, topic, msg) for (lt, s, rig, topic, msg) in _file_messages(p, tset, decode, st))
            for i, p in enumerate(paths)]
    for lt, _i, _s, rig, topic, msg in heapq.merge(*gens, key=lambda x: (x[0], x[1], x[2])):
        st.messages += 1
        yield rig, topic, msg, lt


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """Every metadata record of a recording, by name (a later record of the same name wins); crash tolerant."""
    out: dict[str, dict[str, str]] = {}
    for item in _scan(Path(path), ReadStats(), want_metadata=True, want_chunks=False):
        if item[0] == "metadata":
            out[item[1]] = item[2]
    return out


@dataclass
class FileInfo:
    path: str
    complete: bool                 # ends with a footer (finalised)
    messages: int
    counts: dict[str, int]         # per key expression
    schemas: dict[str, str]        # key expression → schema name ("" = none)
    start_ns: int | None
    end_ns: int | None
    metadata: dict[str, dict[str, str]]
    errors: list[str]


def info(path: str | os.PathLike) -> FileInfo:
    """Scan a recording (crash tolerant): counts per channel, time span, metadata, whether it is complete."""
    st = ReadStats()
    schemas: dict[int, str] = {}
    chans: dict[int, tuple[str, int]] = {}
    counts: dict[str, int] = {}
    meta: dict[str, dict[str, str]] = {}
    lo = hi = None
    for item in _scan(Path(path), st, want_metadata=True):
        kind = item[0]
        if kind == "messages":
            for cid, lt, _data in item[1]:
                k = chans.get(cid, (f"#{cid}", 0))[0]
                counts[k] = counts.get(k, 0) + 1
                lo = lt if lo is None or lt < lo else lo
                hi = lt if hi is None or lt > hi else hi
        elif kind == "schema":
            schemas[item[1]] = item[2]
        elif kind == "channel":
            _, cid, topic, _enc, sid = item
            chans[cid] = (topic, sid)
            counts.setdefault(topic, 0)
        elif kind == "metadata":
            meta[item[1]] = item[2]
    return FileInfo(str(path), str(path) not in st.truncated, sum(counts.values()), counts,
                    {t: schemas.get(sid, "") for t, sid in chans.values()}, lo, hi, meta, st.errors)


def recover(src: str | os.PathLike, dst: str | os.PathLike, *, compression: str | None = "zstd") -> FileInfo:
    """Rewrite a recording cut short into a complete file (summary, indexes, footer).

    Everything up to the last complete record is kept: schemas, channels, messages (with their
    log/publish times and sequence numbers), metadata and attachments.  Returns :func:`info` of the
    new file.
    """
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise UserError(f"{dst}: recover writes a new file; choose another output path")
    st = ReadStats()
    with open(dst, "wb") as fh:
        w = Writer(fh, compression=_COMPRESSION[compression])
        w.start(profile=PROFILE, library="swingsafe mcap_io (recovered)")
        smap: dict[int, int] = {}
        cmap: dict[int, int] = {}
        pending: list[Channel] = []

        def add_channel(c: Channel) -> None:
            if c.id in cmap:
                return
            if c.schema_id and c.schema_id not in smap:
                pending.append(c)
                return
            cmap[c.id] = w.register_channel(c.topic, c.message_encoding, smap.get(c.schema_id, 0), dict(c.metadata))

        for rec in iter_records(src, st, emit_chunks=False):
            if isinstance(rec, Schema):
                if rec.id not in smap:
                    smap[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    for c in [c for c in pending if c.schema_id == rec.id]:
                        pending.remove(c)
                        add_channel(c)
            elif isinstance(rec, Channel):
                add_channel(rec)
            elif isinstance(rec, Message):
                if rec.channel_id in cmap:
                    w.add_message(cmap[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.log_time, rec.create_time, rec.name, rec.media_type, rec.data)
        w.add_metadata("recovery", {"source": str(src), "source_complete": str(str(src) not in st.truncated),
                                    "notes": "; ".join(st.errors) or "source was complete"})
        w.finish()
    return info(dst)


def summary_ok(path: str | os.PathLike) -> bool:
    """True when the file has a readable summary (what Foxglove and ``make_reader`` seek to)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            s = make_reader(fh).get_summary()
        return s is not None and s.statistics is not None
    except Exception:
        return False


__all__ = ["McapWriter", "ReadStats", "FileInfo", "read_messages", "read_metadata", "iter_records", "info",
           "recover", "summary_ok", "topic_type"]
