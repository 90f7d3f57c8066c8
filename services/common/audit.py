"""The always-on audit trail (issue 16): who did what to the lab, accepted or refused, and why.

Every entry is a :class:`schemas.messages.AuditEntry`, appended as one JSON line to
``{state folder}/audit.jsonl`` (``O_APPEND``, fsynced before the call returns, so a power cut
loses no entry that was acknowledged) and published on ``swingsafe/{rig}/audit/{source}``, which
the recorder keeps with the session.  The file is append-only from the lab's side: nothing in
SwingSafe rewrites or truncates it.  Several processes of one laptop lab append to the same
file; each line is written with one ``write`` on an ``O_APPEND`` descriptor, so lines never
interleave.

An audit failure (full disk, read-only folder) never stops a service: it is logged and counted
(``AuditLog.failures``), the entry still goes to the bus.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import msgspec

from schemas.messages import AuditEntry
from services.common.auth import state_dir

FILE = "audit.jsonl"
_enc = msgspec.json.Encoder()
_dec = msgspec.json.Decoder(AuditEntry)
log = logging.getLogger("swingsafe.audit")


def _jsonable(v: Any) -> Any:
    """A value as it can go into JSON (NaN/inf as strings: a hostile value is shown, not lost)."""
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return repr(v)[:500]


class AuditLog:
    def __init__(self, source: str, folder: str | os.PathLike | None = None, rig: str = "",
                 publish: Callable[[AuditEntry], None] | None = None):
        self.source = source
        self.path = state_dir(folder) / FILE
        self.rig = rig
        self.publish = publish
        self.failures = 0
        self.written = 0
        self._lock = threading.Lock()

    def record(self, event: str, ok: bool = True, reason: str = "", **fields: Any) -> AuditEntry:
        for k in ("old", "new"):
            if k in fields:
                fields[k] = _jsonable(fields[k])
        e = AuditEntry(wall_time=time.time(), source=self.source, event=event, ok=ok, reason=str(reason)[:500],
                       rig=fields.pop("rig", self.rig), **fields)
        line = _enc.encode(e) + b"\n"
        with self._lock:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
                try:
                    os.write(fd, line)
                    os.fsync(fd)
                finally:
                    os.close(fd)
                self.written += 1
            except OSError as err:
                self.failures += 1
                log.error("audit log %s not written (%s): %s", self.path, err.strerror, line.decode()[:300])
        if self.publish is not None:
            try:
                self.publish(e)
            except Exception:  # noqa: BLE001 - the file has it; the bus is best effort
                self.failures += 1
                log.exception("audit entry not published")
        return e


def read(path: str | os.PathLike) -> Iterator[AuditEntry]:
    """Every entry of an audit file, oldest first (a torn last line after a crash is skipped)."""
    p = Path(path)
    if not p.exists():
        return
    with p.open("rb") as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                yield _dec.decode(line)
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue
