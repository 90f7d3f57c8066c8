"""Reading SwingSafe recordings (recordings/README.md): checks before a read."""
from __future__ import annotations

import os
import struct
from pathlib import Path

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
    from services.common.mcap_io import ReadStats, read_messages

    st = ReadStats()
    n, t_last = 0, None
    for _rig, _topic, _msg, lt in read_messages(p, decode=False, stats=st):
        n += 1
        t_last = lt if t_last is None or lt > t_last else t_last
    found = (f"{n} messages readable up to log time {t_last / 1e9:.3f} s" if n else "no complete chunk")
    hint = (f"`swingsafe recover {p}` writes a complete copy of them, then analyse that" if n
            else "`swingsafe recover` cannot rebuild it either")
    return f"{p}: recording cut short ({size} bytes, no summary or footer; {found}); {hint}"
