"""Reading SwingSafe recordings through the ``mcap`` library's readers (recordings/README.md).

* A **complete file** is read by ``mcap.reader.make_reader`` (the seeking reader: the summary's chunk
  index, messages in log-time order across chunks).
* A file **cut short** (no footer: a crash, a kill, a full disk) has no summary; it is streamed with
  the library's ``StreamReader`` up to its last complete record, then sorted by log time.  The cut is
  noted in :class:`ReadStats`, never raised; ``swingsafe recover`` writes a complete copy.
* A **damaged chunk** (bad CRC, undecompressable) ends the read there, noted in :class:`ReadStats`.
* The live path's **batches** (``sensors/batch``, ``truth/batch``, ``estimate/batch``) come back as the
  per-sample messages of contract v1, each at its own time (:func:`schemas.batching.expand`).
* A payload that does not decode into its topic's Struct is counted and skipped, never raised.
"""
from __future__ import annotations

import heapq
import io
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as struct_error
from typing import Any, Iterable, Iterator

import msgspec
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from schemas import batching
from schemas.topics import split_key
from services.common.errors import UserError
from services.common.mcap_write import COMPRESSION, PROFILE, topic_type

# what a cut or a damaged chunk raises inside the library's readers
_READ_ERRORS = (McapError, EOFError, ValueError, struct_error, OSError, MemoryError, KeyError)
try:
    import zstandard

    _READ_ERRORS += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover
    pass
try:
    import lz4.frame  # noqa: F401

    _READ_ERRORS += (RuntimeError,)
except ImportError:  # pragma: no cover
    pass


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
    if head != MAGIC:
        fh.close()
        raise UserError(f"{p}: not an MCAP file (bad magic)")
    fh.seek(0)
    return fh


def _summary(fh):
    """``(summary, complete)``: the library's summary (None when the file has none) and whether the
    file ends with a footer (False: cut short)."""
    try:
        s, complete = make_reader(fh).get_summary(), True
    except _READ_ERRORS + (StopIteration,):
        s, complete = None, False
    fh.seek(0)
    return s, complete


def iter_records(path: str | os.PathLike, stats: ReadStats | None = None, emit_chunks: bool = True) -> Iterator[Any]:
    """Every record of a file in stream order, stopping quietly (noted in ``stats``) where it is cut short.

    Raises :class:`UserError` if the file is missing or is not MCAP.  With ``emit_chunks`` chunks come
    whole; otherwise their records (a chunk that does not decompress or fails its CRC ends the read).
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
                    yield from breakup_chunk(rec, validate_crc=True)
                else:
                    yield rec
        except _READ_ERRORS as e:
            if stats is not None:
                stats.truncated.append(str(p))
                stats.errors.append(f"{p}: cut short or damaged after the last complete record ({type(e).__name__})")
            return
        if not footer and stats is not None:
            stats.truncated.append(str(p))


_DECODERS: dict[type, msgspec.json.Decoder] = {}
_ANY = msgspec.json.Decoder()
_DECODE_ERRORS = (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError)


def _decoder(tp: type | None) -> msgspec.json.Decoder:
    if tp is None:
        return _ANY
    d = _DECODERS.get(tp)
    if d is None:
        d = _DECODERS[tp] = msgspec.json.Decoder(tp)
    return d


def _split(key_expr: str) -> tuple[str, str]:
    try:
        return split_key(key_expr)
    except ValueError:
        return "", key_expr


def _raw_messages(path: Path, stats: ReadStats, wanted) -> Iterator[tuple[Channel, Message]]:
    """``(channel, message)`` of the channels ``wanted(channel)`` accepts, in log-time order."""
    with _open(path) as fh:
        summary, complete = _summary(fh)
        if summary is not None and summary.chunk_indexes:
            keep = [c.topic for c in summary.channels.values() if wanted(c)]
            if not keep:
                return
            try:
                for _schema, ch, msg in make_reader(fh, validate_crcs=True).iter_messages(topics=keep):
                    yield ch, msg
            except _READ_ERRORS as e:
                stats.errors.append(f"{path}: a damaged chunk ended the read ({type(e).__name__})")
            return
        # cut short (or no chunk index): stream what is there, then sort (stream order is file order)
        got, n = [], 0
        try:
            for _schema, ch, msg in NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False):
                if wanted(ch):
                    got.append((msg.log_time, n, ch, msg))
                    n += 1
        except _READ_ERRORS as e:
            stats.errors.append(f"{path}: cut short after the last complete record ({type(e).__name__})")
        if not complete:
            stats.truncated.append(str(path))
        got.sort(key=_FIRST_TWO)
        for _lt, _n, ch, msg in got:
            yield ch, msg


def _first_two(x):
    return x[0], x[1]


_FIRST_TWO = _first_two
# Expanded batch samples are logged before their batch: each is held until the stream is this far past
# it, so the output stays in log-time order (a batch spans 10 ms; gait events flush it early).
_HOLD_NS = 200_000_000


def _file_messages(path, topics: set[str] | None, decode: bool, stats: ReadStats, i: int = 0,
                   samples: bool = True) -> Iterator[tuple]:
    """(log_time, i, n, rig, topic, msg) of one file, in log-time order."""
    prefixes = tuple(t[:-1] for t in topics if t.endswith("*")) if topics else ()
    # the names :func:`batching.expand` gives (a pattern such as ``sensors/*``: every sample part)
    want = set(topics) if topics is not None and not prefixes else None
    if topics is not None and samples and decode:
        topics = batching.sources(topics)     # a v1 per-sample topic is read from its batch
    chans: dict[int, tuple] = {}

    def wanted(c: Channel) -> bool:
        rig, name = _split(c.topic)
        ok = topics is None or c.topic in topics or name in topics or any(
            c.topic.startswith(p) or name.startswith(p) for p in prefixes)
        if ok:
            tp = topic_type(c.topic) if c.message_encoding == "json" else None
            chans[c.id] = (c.topic, rig, name, _decoder(tp), samples and decode and batching.is_batch(name))
        return ok

    undec = stats.undecodable
    held: list = []
    n = 0
    for ch, msg in _raw_messages(Path(path), stats, wanted):
        key, rig, name, dec, is_batch = chans[ch.id]
        lt = msg.log_time
        while held and held[0][0] <= lt - _HOLD_NS:
            yield heapq.heappop(held)
        if not decode:
            obj = msg.data
        else:
            try:
                obj = dec.decode(msg.data)
            except _DECODE_ERRORS:
                undec[key] = undec.get(key, 0) + 1
                continue
            if is_batch:
                t_new = obj.t
                for part_name, part in batching.expand(name, obj, want):
                    heapq.heappush(held, (lt - round((t_new - part.t) * 1e9), i, n, rig, part_name, part))
                    n += 1
                continue
        heapq.heappush(held, (lt, i, n, rig, name, obj))
        n += 1
    while held:
        yield heapq.heappop(held)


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
    gens = [_file_messages(p, tset, decode, st, i, samples) for i, p in enumerate(paths)]
    for _lt, _i, _n, rig, topic, msg in (gens[0] if len(gens) == 1 else heapq.merge(*gens)):
        st.messages += 1
        yield rig, topic, msg, _lt


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """Every metadata record of a recording, by name (a later record of the same name wins); crash tolerant."""
    out: dict[str, dict[str, str]] = {}
    p = Path(path)
    with _open(p) as fh:
        summary, _complete = _summary(fh)
        if summary is not None:
            try:
                for md in make_reader(fh).iter_metadata():
                    out[md.name] = dict(md.metadata)
                return out
            except _READ_ERRORS:
                out.clear()
    for rec in iter_records(p, ReadStats()):
        if isinstance(rec, Metadata):
            out[rec.name] = dict(rec.metadata)
    return out


def read_summary_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]] | None:
    """The metadata records of a finalised recording, read through its summary's metadata index (the
    messages are never read); None when the file has no summary (cut short: :func:`recover`)."""
    with _open(Path(path)) as fh:
        summary, _complete = _summary(fh)
        if summary is None:
            return None
        try:
            return {md.name: dict(md.metadata) for md in make_reader(fh).iter_metadata()}
        except _READ_ERRORS:
            return None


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
    """A recording's channels, counts per channel, time span, metadata and whether it is complete:
    from the summary of a complete file, by streaming one cut short."""
    p = Path(path)
    st = ReadStats()
    with _open(p) as fh:
        s, _complete = _summary(fh)
    if s is not None and s.statistics is not None:
        cnt = s.statistics.channel_message_counts
        counts = {c.topic: cnt.get(c.id, 0) for c in s.channels.values()}
        schemas = {c.topic: (s.schemas[c.schema_id].name if c.schema_id in s.schemas else "")
                   for c in s.channels.values()}
        n = s.statistics.message_count
        lo, hi = (s.statistics.message_start_time, s.statistics.message_end_time) if n else (None, None)
        return FileInfo(str(p), True, n, counts, schemas, lo, hi, read_metadata(p), [])
    sch: dict[int, str] = {}
    chans: dict[int, tuple[str, int]] = {}
    counts, meta = {}, {}
    lo = hi = None
    for rec in iter_records(p, st, emit_chunks=False):
        if isinstance(rec, Message):
            k = chans.get(rec.channel_id, (f"#{rec.channel_id}", 0))[0]
            counts[k] = counts.get(k, 0) + 1
            lo = rec.log_time if lo is None or rec.log_time < lo else lo
            hi = rec.log_time if hi is None or rec.log_time > hi else hi
        elif isinstance(rec, Schema):
            sch[rec.id] = rec.name
        elif isinstance(rec, Channel):
            chans[rec.id] = (rec.topic, rec.schema_id)
            counts.setdefault(rec.topic, 0)
        elif isinstance(rec, Metadata):
            meta[rec.name] = dict(rec.metadata)
    return FileInfo(str(p), str(p) not in st.truncated, sum(counts.values()), counts,
                    {t: sch.get(sid, "") for t, sid in chans.values()}, lo, hi, meta, st.errors)


def rewrite(src: str | os.PathLike, dst: str | os.PathLike, *, compression: str | None = "zstd",
            zstd_level: int = 1, metadata: dict[str, dict[str, str]] | None = None,
            stats: ReadStats | None = None) -> FileInfo:
    """Copy every record up to the last complete one into a new, complete file (summary, indexes,
    footer), through the library's Writer: schemas, channels, messages with their log/publish times
    and sequence numbers, metadata (then ``metadata``) and attachments.  Returns :func:`info` of it."""
    from services.common.mcap_write import _ZSTD

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise UserError(f"{dst}: writes a new file; choose another output path")
    st = stats if stats is not None else ReadStats()
    with open(dst, "wb") as fh:
        _ZSTD.level = zstd_level
        w = Writer(fh, compression=COMPRESSION[compression])
        w.start(profile=PROFILE, library="swingsafe mcap_read.rewrite")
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
        for name, data in (metadata or {}).items():
            w.add_metadata(name, data)
        _ZSTD.level = zstd_level
        w.finish()
    return info(dst)


def recover(src: str | os.PathLike, dst: str | os.PathLike, *, compression: str | None = "zstd") -> FileInfo:
    """Rewrite a recording cut short into a complete file (:func:`rewrite`), with a ``recovery``
    metadata record saying whether the source was complete and what was cut."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise UserError(f"{dst}: recover writes a new file; choose another output path")
    st = ReadStats()
    # the note needs the read's outcome, so the source is scanned first (cheap next to the copy)
    for _ in iter_records(src, st, emit_chunks=False):
        pass
    return rewrite(src, dst, compression=compression, metadata={"recovery": {
        "source": str(src), "source_complete": str(str(src) not in st.truncated),
        "notes": "; ".join(st.errors) or "source was complete"}})


def summary_ok(path: str | os.PathLike) -> bool:
    """True when the file has a readable summary (what Foxglove and ``make_reader`` seek to)."""
    try:
        with open(path, "rb") as fh:
            s = make_reader(fh).get_summary()
        return s is not None and s.statistics is not None
    except Exception:
        return False


MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LEN = 9 + 20          # footer record (opcode, length, summary start, summary offset start, crc)

_KNOWN = [(b"PK\x03\x04", "a zip archive"), (b"\x1f\x8b", "a gzip file"), (b"\x28\xb5\x2f\xfd", "a zstd stream"),
          (b"#ROSBAG", "a ROS 1 bag"), (b"SQLite format 3", "an SQLite database (a ROS 2 bag?)"),
          (b"%PDF", "a PDF"), (b"\x89PNG", "a PNG image"), (b"{", "JSON text"), (b"[", "JSON text")]


def _foreign(head: bytes) -> str:
    for sig, what in _KNOWN:
        if head.startswith(sig):
            return what
    try:
        head.decode("utf-8")
        return "text"
    except UnicodeDecodeError:
        return "binary data"


def diagnose(path: str | os.PathLike) -> str | None:
    """None for a complete MCAP file; otherwise one line saying what the file is (empty, not MCAP,
    cut short: how much of it is readable) and what ``swingsafe recover`` can do about it."""
    p = Path(path)
    try:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            head = fh.read(64)
            tail = b""
            if size >= len(MAGIC) + _FOOTER_LEN:
                fh.seek(size - len(MAGIC) - _FOOTER_LEN)
                tail = fh.read()
    except FileNotFoundError:
        return f"{p}: no such recording"
    except IsADirectoryError:
        return f"{p}: is a directory, not an MCAP recording"
    except OSError as e:
        return f"{p}: cannot open: {e.strerror}"
    if size == 0:
        return (f"{p}: empty file (0 bytes), not a recording; nothing to analyse "
                f"(`swingsafe recover` rebuilds recordings cut short, but this one holds no data)")
    if not head.startswith(MAGIC):
        if MAGIC.startswith(head):
            return (f"{p}: only {size} bytes, cut inside the MCAP magic; nothing to analyse "
                    f"(`swingsafe recover` needs at least one complete chunk)")
        return (f"{p}: not an MCAP file ({size} bytes of {_foreign(head)}, starting {head[:8]!r}); "
                f"`swingsafe recover` only repairs MCAP recordings cut short")
    complete = (len(tail) == len(MAGIC) + _FOOTER_LEN and tail.endswith(MAGIC) and tail[0] == 0x02
                and struct.unpack_from("<Q", tail, 1)[0] == 20)
    if complete:
        return None
    st = ReadStats()
    n, t_last = 0, None
    for _rig, _topic, _msg, lt in read_messages(p, decode=False, stats=st):
        n += 1
        t_last = lt if t_last is None or lt > t_last else t_last
    found = (f"{n} messages readable up to log time {t_last / 1e9:.3f} s" if n else "no complete chunk")
    hint = (f"`swingsafe recover {p}` writes a complete copy of them, then analyse that" if n
            else "`swingsafe recover` cannot rebuild it either")
    return f"{p}: recording cut short ({size} bytes, no summary or footer; {found}); {hint}"
