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
from array import array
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
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer  # recover() only

from schemas.export import schema_name, schema_text
from schemas import batching
from schemas.topics import split_key, type_for
from services.common.errors import UserError

PROFILE = "swingsafe"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE,
                "none": CompressionType.NONE, "": CompressionType.NONE}


from services.common.codec import ENCODER as _ENCODER  # noqa: E402  (one encoder for wire and file)


_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK = struct.Struct("<QQQI")
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER, _OP_METADATA = 0x03, 0x04, 0x05, 0x06, 0x02, 0x0C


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

    The records are written here rather than by ``mcap.Writer``, whose per-message object and stream
    calls cost ~7 µs a message (a batch session writes ~5000 a simulated second).  A message is one
    ``struct.pack_into`` and one ``msgspec`` ``encode_into`` straight into the open chunk's buffer;
    the chunk's message indexes are built in bulk when it closes.  The layout is the MCAP spec's:
    schema and channel records inside the chunk that first uses them (a file cut short stays
    readable by streaming), message indexes after each chunk, and on close a summary (schemas,
    channels, statistics, chunk and metadata indexes), summary offsets and the footer.
    """

    def __init__(self, path: str | os.PathLike, *, metadata: dict[str, dict[str, str]] | None = None,
                 chunk_size: int = 1 << 20, compression: str | None = "zstd",
                 flush_interval_s: float | None = None, profile: str = PROFILE):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression {compression!r}: expected zstd, lz4 or None")
        self.path = Path(path)
        self.compression = _COMPRESSION_NAME[compression]
        self._compress = _compressor(self.compression)
        self.chunk_size = int(chunk_size)
        self._fh = open(self.path, "wb")
        head = _MAGIC + _record(0x01, _s(profile) + _s("swingsafe mcap_io"))
        self._fh.write(head)
        self._fh.flush()  # the header is on disk at once: even an empty crashed file is MCAP
        self._pos = len(head)                     # file offset of the next record
        self._lock = threading.Lock()
        self._closed = False
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._schemas: dict[type, int] = {}
        self._channels: dict[str, int] = {}
        self._schema_recs: list[bytes] = []
        self._channel_recs: list[bytes] = []
        self._seq: list[int] = [0]                 # per channel id (1-based), next sequence number
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._t_lo: int | None = None
        self._t_hi: int | None = None
        self._done = 0            # messages in closed chunks
        self._flushed = 0         # messages handed to the OS
        self._new_chunk()
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # ------------------------------------------------------------ writing
    def _new_chunk(self) -> None:
        self._buf = bytearray()
        self._idx = array("Q")   # (channel id, log time, offset in the chunk) per message

    def _channel(self, key_expr: str) -> int:
        cid = self._channels.get(key_expr)
        if cid is None:
            tp = topic_type(key_expr)
            sid = 0
            if tp is not None:
                sid = self._schemas.get(tp, 0)
                if not sid:
                    sid = self._schemas[tp] = len(self._schemas) + 1
                    rec = _record(0x03, _U16.pack(sid) + _s(schema_name(tp)) + _s("jsonschema")
                                  + _s(schema_text(tp).encode()))
                    self._schema_recs.append(rec)
                    self._buf += rec
            cid = self._channels[key_expr] = len(self._channels) + 1
            if cid > 0xFFFF:
                raise ValueError(f"{self.path}: more than 65535 channels")
            rec = _record(0x04, struct.pack("<HH", cid, sid) + _s(key_expr) + _s("json") + _U32.pack(0))
            self._channel_recs.append(rec)
            self._buf += rec
            self._seq.append(0)
        return cid

    def write(self, key_expr: str, msg: Any, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write one message: a msgspec Struct (or anything msgspec encodes) or JSON bytes as received."""
        lt = int(log_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: writer is closed")
            self._add(key_expr, msg, lt, lt if publish_time_ns is None else int(publish_time_ns))
            if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()

    def write_many(self, items: Iterable[tuple[str, Any, int]]) -> None:
        """Write ``(key_expr, msg, log_time_ns)`` items in order (publish time = log time)."""
        self._write((k, msg, int(lt), int(lt)) for k, msg, lt in items)

    def write_rig_time(self, items: Iterable[tuple[str, Any]], fallback_ns: int) -> None:
        """Batch sessions: write ``(key_expr, msg)`` items logged at their rig time ``msg.t`` (ns; at
        ``fallback_ns`` when the message has no finite ``t``).  One call per simulated step: this is
        :meth:`_add` inlined, the hot loop of ``simulate``."""
        fallback_ns = int(fallback_ns)
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: writer is closed")
            channels, seqs, idx_extend = self._channels, self._seq, self._idx.extend
            buf, limit = self._buf, self.chunk_size
            for key_expr, msg in items:
                t = getattr(msg, "t", None)
                if t.__class__ is float and -_INF < t < _INF:
                    ns = round(t * 1e9)
                    if ns < 0:
                        ns = 0
                else:
                    ns = fallback_ns
                cid = channels.get(key_expr)
                if cid is None or isinstance(msg, (bytes, bytearray, memoryview)):
                    self._add(key_expr, msg, ns, ns)
                    buf, idx_extend = self._buf, self._idx.extend
                    continue
                o = len(buf)
                buf += _MSG_PAD
                try:
                    _ENCODE_INTO(msg, buf, o + _MSG_HEAD)
                except BaseException:
                    del buf[o:]
                    raise
                seq = seqs[cid]
                seqs[cid] = seq + 1
                _MSG_HDR.pack_into(buf, o, 0x05, len(buf) - o - 9, cid, seq & 0xFFFFFFFF, ns, ns)
                idx_extend((cid, ns, o))
                if o >= limit:
                    self._close_chunk()
                    buf, idx_extend = self._buf, self._idx.extend
            self._after_write()

    def _write(self, items) -> None:
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: writer is closed")
            add = self._add
            for key_expr, msg, lt, pt in items:
                add(key_expr, msg, lt, pt)
            self._after_write()

    def _add(self, key_expr: str, msg: Any, lt: int, pt: int) -> None:
        cid = self._channels.get(key_expr) or self._channel(key_expr)
        buf = self._buf
        o = len(buf)
        buf += _MSG_PAD
        if isinstance(msg, (bytes, bytearray, memoryview)):
            buf += msg
        else:
            try:
                _ENCODE_INTO(msg, buf, o + _MSG_HEAD)
            except BaseException:
                del buf[o:]   # nothing half-written stays in the chunk
                raise
        seq = self._seq[cid]
        self._seq[cid] = seq + 1
        _MSG_HDR.pack_into(buf, o, 0x05, len(buf) - o - 9, cid, seq & 0xFFFFFFFF, lt, pt)
        self._idx.extend((cid, lt, o))
        if o >= self.chunk_size:
            self._close_chunk()

    def _after_write(self) -> None:
        if self.flush_interval_s is not None and time.monotonic() - self._last_flush >= self.flush_interval_s:
            self._flush_locked()

    @property
    def messages(self) -> int:
        """Messages written so far."""
        return self._done + len(self._idx) // 3

    def _close_chunk(self) -> None:
        """Compress the open chunk and write it with its message indexes (to the file object)."""
        buf, idx = self._buf, self._idx
        if not buf:
            return
        self._new_chunk()
        self._done += len(idx) // 3
        records = bytes(buf)
        crc = zlib.crc32(records)
        if idx:
            a = np.frombuffer(idx, dtype=np.uint64).reshape(-1, 3)
            t_lo, t_hi = int(a[:, 1].min()), int(a[:, 1].max())
            self._t_lo = t_lo if self._t_lo is None else min(self._t_lo, t_lo)
            self._t_hi = t_hi if self._t_hi is None else max(self._t_hi, t_hi)
        else:
            a, t_lo, t_hi = None, 0, 0
        data = self._compress(records) if self._compress is not None else records
        body = (_CHUNK.pack(t_lo, t_hi, len(records), crc) + _s(self.compression) + _U64.pack(len(data)))
        chunk_start = self._pos
        chunk_len = 9 + len(body) + len(data)
        parts = [_REC.pack(0x06, len(body) + len(data)), body, data]
        pos = chunk_start + chunk_len
        offsets = []
        if a is not None:
            order = np.argsort(a[:, 0], kind="stable")
            a = a[order]
            cids, starts = np.unique(a[:, 0], return_index=True)
            bounds = list(starts[1:]) + [len(a)]
            for cid, lo, hi in zip(cids.tolist(), starts.tolist(), bounds):
                pairs = np.ascontiguousarray(a[lo:hi, 1:], dtype="<u8").tobytes()
                rec = _REC.pack(0x07, 2 + 4 + len(pairs)) + _U16.pack(cid) + _U32.pack(len(pairs)) + pairs
                offsets.append((cid, pos))
                parts.append(rec)
                pos += len(rec)
        self._fh.write(b"".join(parts))
        mi_len = pos - chunk_start - chunk_len
        self._pos = pos
        offs = b"".join(struct.pack("<HQ", c, o) for c, o in offsets)
        self._chunk_indexes.append(_record(0x08, struct.pack("<QQQQ", t_lo, t_hi, chunk_start, chunk_len)
                                           + _U32.pack(len(offs)) + offs + _U64.pack(mi_len)
                                           + _s(self.compression) + _U64.pack(len(data)) + _U64.pack(len(records))))

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A metadata record; values are stringified (MCAP metadata is str → str)."""
        kv = b"".join(_s(str(k)) + _s(v if isinstance(v, str) else str(v)) for k, v in data.items())
        rec = _record(0x0C, _s(name) + _U32.pack(len(kv)) + kv)
        with self._lock:
            if self._closed:
                raise ValueError(f"{self.path}: writer is closed")
            self._metadata_indexes.append(_record(0x0D, _U64.pack(self._pos) + _U64.pack(len(rec)) + _s(name)))
            self._fh.write(rec)
            self._pos += len(rec)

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

    @property
    def unflushed(self) -> int:
        """Messages written since the last flush (lost if the process is killed now)."""
        return self.messages - self._flushed

    def _flush_locked(self) -> None:
        self._close_chunk()
        self._fh.flush()
        self._last_flush = time.monotonic()
        self._flushed = self._done

    def _finish(self) -> None:
        self._close_chunk()
        fh = self._fh
        fh.write(_record(0x0F, _U32.pack(0)))       # data end; 0 = no data-section CRC
        self._pos += 13
        summary_start = self._pos
        groups = [(0x03, self._schema_recs), (0x04, self._channel_recs)]
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in enumerate(self._seq) if cid)
        stats = (struct.pack("<QHIIIIQQ", self.messages, len(self._schema_recs), len(self._channel_recs), 0,
                             len(self._metadata_indexes), len(self._chunk_indexes), self._t_lo or 0, self._t_hi or 0)
                 + _U32.pack(len(counts)) + counts)
        groups += [(0x0B, [_record(0x0B, stats)]), (0x08, self._chunk_indexes), (0x0D, self._metadata_indexes)]
        summary, offsets, pos = [], [], summary_start
        for op, recs in groups:
            if recs:
                n = sum(len(r) for r in recs)
                summary += recs
                offsets.append(_record(0x0E, struct.pack("<BQQ", op, pos, n)))
                pos += n
        summary_offset_start = pos
        tail = b"".join(summary) + b"".join(offsets)
        footer_head = _REC.pack(0x02, 20) + _U64.pack(summary_start) + _U64.pack(summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(tail))
        fh.write(tail + footer_head + _U32.pack(crc) + _MAGIC)

    def close(self) -> None:
        """Finish the file: last chunk, summary (schemas, channels, statistics, indexes) and footer."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._finish()
                self._fh.flush()
                os.fsync(self._fh.fileno())
            finally:
                self._fh.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def counts(self) -> dict[str, int]:
        """Messages written per key expression."""
        return {k: self._seq[cid] for k, cid in self._channels.items()}

    def __enter__(self) -> "McapWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_MAGIC = b"\x89MCAP0\r\n"
_MSG_HDR = struct.Struct("<BQHIQQ")      # record opcode and length, then the Message fields before the data
_MSG_HEAD = _MSG_HDR.size
_MSG_PAD = bytes(_MSG_HEAD)
_COMPRESSION_NAME = {"zstd": "zstd", "lz4": "lz4", None: "", "none": "", "": ""}
_ENCODE_INTO = _ENCODER.encode_into
_INF = float("inf")


def _s(v: str | bytes) -> bytes:
    """An MCAP string (or byte array): u32 length, then the bytes."""
    b = v.encode() if isinstance(v, str) else v
    return struct.pack("<I", len(b)) + b


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _compressor(name: str):
    if name == "zstd":
        import zstandard

        # Level 1, not the library's 3: on SwingSafe sessions it is ~2.5x faster and 10% smaller.
        return zstandard.ZstdCompressor(level=1).compress
    if name == "lz4":
        import lz4.frame

        return lz4.frame.compress
    return None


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


def _scan(path: Path, stats: ReadStats, want_metadata: bool = False, want_chunks: bool = True,
          keep: set[int] | None = None) -> Iterator[tuple]:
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
                            yield from _chunk_records(data, path, stats, keep)
                    elif op == _OP_MESSAGE:
                        cid, _seq, lt, _pt = _MSG.unpack_from(buf, body_at)
                        if keep is None or cid in keep:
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


def _chunk_records(data: bytes, path, stats: ReadStats, keep: set[int] | None = None) -> Iterator[tuple]:
    """The records of one decompressed chunk; messages of channels outside ``keep`` (when given) are
    skipped unsliced.  ``keep`` may grow while this runs: channel records are yielded before the
    messages that follow them."""
    msgs = []
    add = msgs.append
    off, end = 0, len(data)
    view = memoryview(data)
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG_HDR.unpack_from
    try:
        while off + 9 <= end:
            if data[off] == _OP_MESSAGE:
                _op, length, cid, _seq, lt, _pt = unpack_msg(data, off)
                stop = off + 9 + length
                if stop > end:
                    raise _Cut
                if keep is None or cid in keep:
                    add((cid, lt, view[off + 31:stop]))
                off = stop
                continue
            op, length = unpack_rec(data, off)
            b = off + 9
            if op == _OP_CHANNEL or op == _OP_SCHEMA:
                if msgs:
                    yield ("messages", msgs)
                    msgs = []
                    add = msgs.append
                body = view[b:b + length]
                yield ("channel", *_channel(body)) if op == _OP_CHANNEL else ("schema", *_schema(body))
            off = b + length
    except (_Cut, struct_error):
        stats.errors.append(f"{path}: a damaged chunk was cut short")
    if msgs:
        yield ("messages", msgs)


def _file_batches(path, topics: set[str] | None, decode: bool, stats: ReadStats, i: int = 0,
                  samples: bool = True) -> Iterator[list]:
    """Lists of (log_time, i, seq, rig, topic, msg) of one file, one per chunk, each sorted by log time."""
    channels: dict[int, tuple[str, str, str, Any]] = {}   # wanted channel id → key, rig, topic, decoder
    keep: set[int] = set()
    prefixes = tuple(t[:-1] for t in topics if t.endswith("*")) if topics else ()
    # the names :func:`batching.expand` gives (a pattern such as ``sensors/*``: every sample part)
    want = set(topics) if topics is not None and not prefixes else None
    if topics is not None and samples:
        topics = batching.sources(topics)     # a v1 per-sample topic is read from its batch
    n = 0
    undec = stats.undecodable
    errors = (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError)
    for item in _scan(Path(path), stats, keep=keep):
        kind = item[0]
        if kind == "schema":
            continue
        if kind == "channel":
            _, cid, key, enc, _sid = item
            rig, topic = _split(key)
            if topics is None or key in topics or topic in topics or any(
                    key.startswith(p) or topic.startswith(p) for p in prefixes):
                tp = topic_type(key) if enc == "json" else None
                channels[cid] = (key, rig, topic, _decoder(tp) if tp is not None else _ANY)
                keep.add(cid)
            else:
                channels.pop(cid, None)
                keep.discard(cid)
            continue
        batch = []
        add = batch.append
        get = channels.get
        for cid, lt, data in item[1]:
            ch = get(cid)
            if ch is None:
                continue
            if decode:
                try:
                    obj = ch[3].decode(data)
                except errors:
                    undec[ch[0]] = undec.get(ch[0], 0) + 1
                    continue
                if samples and batching.is_batch(ch[2]):
                    # each sample at its own time: the batch was logged when its newest sample was
                    t_new = obj.t
                    for name, part in batching.expand(ch[2], obj, want):
                        add((lt - round((t_new - part.t) * 1e9), i, n, ch[1], name, part))
                        n += 1
                    continue
            else:
                obj = bytes(data)
            add((lt, i, n, ch[1], ch[2], obj))
            n += 1
        if len(batch) > 1:
            batch.sort(key=_SORT_KEY)
        if batch:
            yield batch


def _sort_key(x):
    return x[0], x[2]


_SORT_KEY = _sort_key


def read_messages(paths: str | os.PathLike | Iterable[str | os.PathLike], topics: Iterable[str] | None = None,
                  decode: bool = True, stats: ReadStats | None = None,
                  samples: bool = True) -> Iterator[tuple[str, str, Any, int]]:
    """``(rig, topic_name, msg, log_time_ns)`` from one or more recordings, in log-time order.

    ``topics``: topic names (``sensors/imu``) or full key expressions to keep (default: all); an
    entry ending in ``*`` keeps every name or key with that prefix (``status/*``).
    ``decode``: msgspec Structs of the topic map (a plain JSON value for a key outside it); with
    ``decode=False`` the raw JSON bytes.  Keys that are not ``swingsafe/...`` come with rig ``""``
    and the whole key as topic name.  Undecodable payloads and truncations are noted in ``stats``.
    A missing or non-MCAP file raises :class:`UserError` before anything is yielded.
    ``samples`` (with ``decode``): the live path's batches come as the per-sample messages they
    carry (:func:`schemas.batching.expand`: ``sensors/imu`` … ``estimate/leg``, and ``sensors/frame``),
    each logged at its own time; ``samples=False``: as recorded.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    for p in paths:  # fail fast, before yielding anything
        _open(p).close()
    st = stats if stats is not None else ReadStats()
    tset = set(topics) if topics is not None else None
    if len(paths) == 1:
        for batch in _file_batches(paths[0], tset, decode, st, samples=samples):
            st.messages += len(batch)
            for lt, _i, _n, rig, topic, msg in batch:
                yield rig, topic, msg, lt
        return
    gens = [(x for batch in _file_batches(p, tset, decode, st, i, samples) for x in batch)
            for i, p in enumerate(paths)]
    for lt, _i, _n, rig, topic, msg in heapq.merge(*gens, key=_MERGE_KEY):
        st.messages += 1
        yield rig, topic, msg, lt


def _merge_key(x):
    return x[0], x[1], x[2]


_MERGE_KEY = _merge_key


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
