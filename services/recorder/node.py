"""The recorder service: every topic of one rig (or of all rigs) into MCAP (recordings/README.md).

* Raw subscription on ``swingsafe/{rig}/**`` (``recorder.all_rigs``: ``swingsafe/*/**``); payloads are
  written as received (no decode, no re-encode), one channel per key, one JSON Schema per type.  The
  1 kHz streams arrive as 10-sample batches at 100 Hz (``schemas/topics.py``).
* **Loss bound.** The open chunk is handed to the OS at least every ``recorder.max_loss_s`` (on a
  write, and on the heartbeat when the bus is quiet), so a SIGKILL loses at most the newest
  ``max(recorder.max_loss_s, heartbeat period + 0.05 s)`` of messages; the rest is readable and
  ``swingsafe recover`` rebuilds the summary.  SIGTERM finalises the file (summary, index, footer).
* **Full disk** (any OSError while writing): the recording stops, status state ``error`` with the
  reason, messages are counted as ``lost_disk``; the service keeps running and never touches the
  other services.
* **Control** (the dashboard's protocol, ``web/recording.py``): on ``swingsafe/{rig}/recorder/control`` a
  signed :class:`schemas.messages.ParamSet` (lab-secret HMAC, checked by the node's
  :class:`~services.common.auth.RequestVerifier` like every parameter change) with
  ``key = "recorder.control"`` and ``value = {"cmd": "start"|"stop"|"status", "session": str, "notes": str}``.
  Unsigned, stale, replayed or malformed requests change nothing and are counted (``control_rejected``).
  The state goes out on ``swingsafe/{rig}/recorder/state`` on every change and with each heartbeat, as
  JSON ``{recording, session, notes, path, messages, bytes, started_wall, error, last_request, last_ok,
  last_reason, wall_time}``.
* Counters in ``status/recorder``: ``recv.<topic>`` per topic received (``<rig>/<topic>`` with all rigs),
  ``written``, ``lost_disk``, ``recording`` (0/1), ``bytes``, ``control_rejected``.
"""
from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import subprocess
import time
from datetime import datetime, timezone
from pathlib import Path

import msgspec

from schemas import resolution, topics
from schemas.messages import ParamSet
from services.common.mcap_io import McapWriter
from services.common.runtime import Node
from services.recorder import sessions

_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


class _T(msgspec.Struct):
    t: float | None = None


class _Ev(msgspec.Struct):      # what the session summary counts of gait/events and truth/trips
    kind: str = ""
    swing: int = -1
    controller: str = ""


_EV = msgspec.json.Decoder(_Ev)


_T_DECODER = msgspec.json.Decoder(_T)
_PARAMSET = msgspec.json.Decoder(ParamSet)
CONTROL_KEY = "recorder.control"
_ANY = msgspec.json.Decoder()


def software_version() -> str:
    try:
        from importlib.metadata import version

        v = version("swingsafe")
    except Exception:  # noqa: BLE001
        v = "unknown"
    try:
        root = Path(__file__).resolve().parents[2]
        rev = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=2).stdout.strip()
        if rev:
            v += f"+{rev}"
    except Exception:  # noqa: BLE001
        pass
    return v


def session_metadata(cfg, rig: str, session: str, notes: str, log_time: str, extra: dict | None = None) -> dict:
    """The metadata records of a recording: ``session`` and ``config`` (every key in force, JSON values)."""
    sess = {"rig": rig, "session": session, "notes": notes, "software_version": software_version(),
            "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "host": socket.gethostname(),
            "log_time": ("receive wall time, ns since the Unix epoch" if log_time == "wall"
                         else "rig time t of the message, ns"),
            "format": "swingsafe recording v1 (recordings/README.md)"}
    sess.update({k: str(v) for k, v in (extra or {}).items()})
    conf = {k: json.dumps(v) for k, v in cfg.as_dict().items()} if hasattr(cfg, "as_dict") else {}
    return {"session": sess, "config": conf, "resolution": resolution.metadata()}


class RecorderNode(Node):
    name = "recorder"

    def setup(self) -> None:
        c = self.cfg
        self.all_rigs = bool(c["recorder.all_rigs"])
        self.pattern = f"{topics.ROOT}/*/**" if self.all_rigs else f"{topics.ROOT}/{self.rig}/**"
        self.control_key = topics.key(self.rig, "recorder/control")
        self.writer: McapWriter | None = None
        self.path: str = ""
        self.session_name = ""
        self.notes = ""
        self.error = ""
        self.recv: dict[str, int] = {}
        self.written = 0
        self.lost_disk = 0
        self.control_rejected = 0
        self.last_pub: dict[str, dict[str, float]] = {}   # service → latest counters of its status
        self._last_rig_t = 0.0
        self._state_pub = self.publisher("recorder/state")
        self._last = ("", True, "")
        self.started_wall = 0.0
        self.tally = sessions.Tally()
        self.free_gb = -1.0
        self.warning = ""
        self.subscribe_raw(self.pattern, self.on_sample)
        if c["recorder.autostart"] or c["recorder.out"]:
            self.start(c["recorder.session"], c["recorder.notes"], c["recorder.out"] or None)

    # ------------------------------------------------------------ samples
    def _topic_label(self, key: str) -> str:
        try:
            rig, name = topics.split_key(key)
        except ValueError:
            return key
        return f"{rig}/{name}" if self.all_rigs else name

    def on_sample(self, key: str, payload: bytes) -> None:
        if key == self.control_key:
            self.on_control(payload)
        label = self._topic_label(key)
        self.recv[label] = self.recv.get(label, 0) + 1
        if "/status/" in key:
            try:
                st = _ANY.decode(payload)
                if isinstance(st, dict) and isinstance(st.get("counters"), dict):
                    self.last_pub[label] = st["counters"]
            except msgspec.DecodeError:
                pass
        w = self.writer
        if w is None:
            return
        if key.endswith("/gait/events") or key.endswith("/truth/trips"):
            try:      # rare messages: the summary's swings and trips per controller
                ev = _EV.decode(payload)
                self.tally.see(key.rsplit("/", 2)[-2] + "/" + key.rsplit("/", 1)[-1], ev.kind, ev.swing, ev.controller)
            except (msgspec.DecodeError, msgspec.ValidationError):
                pass
        if self.cfg["recorder.log_time"] == "rig":
            try:
                t = _T_DECODER.decode(payload).t
            except (msgspec.DecodeError, msgspec.ValidationError):
                t = None
            if t is not None and math.isfinite(t):
                self._last_rig_t = t
            lt = int(round(self._last_rig_t * 1e9))
        else:
            lt = time.time_ns()
        try:
            w.write(key, payload, lt)
            self.written += 1
        except OSError as e:
            self._disk_error(e)

    def _disk_error(self, e: OSError) -> None:
        self.lost_disk += 1
        w, self.writer = self.writer, None
        why = os.strerror(e.errno) if e.errno else str(e)
        self.error = f"{self.path}: recording stopped: {why}"
        self.set_state("error", self.error)
        if w is not None:
            try:
                w.close()
            except Exception:  # noqa: BLE001 - the disk is full; the file may stay unfinished (recoverable)
                pass
            self._write_summary(w, cut=why)
        self._announce(ok=False, reason=self.error, request_id="")

    def _summary(self, w, cut: str = "") -> dict:
        return self.tally.summary(session=self.session_name, notes=self.notes,
                                  rig="*" if self.all_rigs else self.rig, started_wall=self.started_wall,
                                  stopped_wall=time.time(), messages=w.messages, cut=cut)

    def _write_summary(self, w, cut: str = "") -> None:
        """The sidecar the Sessions panel lists from (never the recording itself); best effort."""
        try:
            sessions.write_sidecar(self.path, self._summary(w, cut))
        except OSError as e:
            self.log.warning("%s: no session summary written: %s", self.path, e)

    # ------------------------------------------------------------ control
    def on_control(self, payload: bytes) -> None:
        rid = ""
        try:
            req = _PARAMSET.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            self._reject("", f"undecodable control request: {e}"[:200])
            return
        rid = req.request_id
        reason = self.verifier.check(req)
        if not reason and req.key != CONTROL_KEY:
            reason = f"not a recorder control request (key {req.key!r})"
        cmd = req.value.get("cmd") if isinstance(req.value, dict) else None
        if not reason and cmd not in ("start", "stop", "status"):
            reason = f"unknown recorder command {cmd!r}; expected start, stop or status"
        if reason:
            self._reject(rid, reason)
            self._audit_control(req, cmd, False, reason)
            return
        if cmd in ("start", "stop"):
            # audited once the command has run: what the recorder did, or why not (already recording, ...)
            self._audit_after = (req, cmd)
        if cmd == "start":
            if self.writer is not None:
                self._announce(ok=False, reason=f"already recording to {self.path}", request_id=rid)
                return
            self.start(str(req.value.get("session", "")), str(req.value.get("notes", "")), None, request_id=rid)
        elif cmd == "stop":
            if self.writer is None:
                self._announce(ok=False, reason="not recording", request_id=rid)
                return
            self.stop(request_id=rid)
        else:
            self._announce(ok=True, request_id=rid)

    def _audit_control(self, req, cmd, ok: bool, reason: str) -> None:
        if self.audit is None:
            return
        self.audit.record("record_start" if cmd == "start" else "record_stop" if cmd == "stop" else "record_control",
                          ok=ok, reason=reason or (f"recording to {self.path}" if cmd == "start" else f"saved {self.path}"),
                          actor=f"{req.sender}:{req.session}"[:200], request_id=str(req.request_id)[:64],
                          new=req.value if isinstance(req.value, dict) else None)

    def _reject(self, rid: str, reason: str) -> None:
        self.control_rejected += 1
        self.log.warning("refused recorder control: %s", reason)
        self._announce(ok=False, reason=reason, request_id=rid)

    def _new_path(self, session: str) -> Path:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        name = _SAFE.sub("_", session).strip("_") or "session"
        d = Path(self.cfg["recorder.dir"])
        p = d / f"{name}_{self.rig}_{stamp}.mcap"
        i = 1
        while p.exists():
            p = d / f"{name}_{self.rig}_{stamp}_{i}.mcap"
            i += 1
        return p

    # ------------------------------------------------------------ disk
    def _free(self, folder: Path) -> float:
        """Free space of ``folder`` (or its nearest existing parent), GB; -1 if it cannot be read."""
        d = folder
        while not d.exists() and d != d.parent:
            d = d.parent
        try:
            return shutil.disk_usage(d).free / 1e9
        except OSError:
            return -1.0

    def check_disk(self, folder: Path | None = None) -> str:
        """Free space against ``recorder.min_free_gb``: sets :attr:`warning`; returns why a recording
        must not start or go on ('' when it may)."""
        folder = folder or (Path(self.path).parent if self.writer is not None and self.path
                            else Path(self.cfg["recorder.dir"]))
        self.free_gb = free = self._free(folder)
        need = float(self.cfg["recorder.min_free_gb"])
        if free < 0 or need <= 0:
            self.warning = ""
            return ""
        if free < need:
            self.warning = f"{free:.3f} GB free in {folder}, below recorder.min_free_gb = {need:g} GB"
            return self.warning
        self.warning = (f"only {free:.3f} GB free in {folder} (recorder.min_free_gb = {need:g} GB; "
                        f"warning below {need / 0.8:g} GB)" if free < need / 0.8 else "")
        return ""

    def start(self, session: str = "", notes: str = "", path: str | None = None, request_id: str = "") -> bool:
        c = self.cfg
        p = Path(path) if path else self._new_path(session)
        why = self.check_disk(p.parent)
        if why:
            self.path = str(p)
            self.error = f"not recording: {why}"
            self.set_state("error", self.error)
            self.log.warning("%s", self.error)
            self._announce(ok=False, reason=self.error, request_id=request_id)
            return False
        self.session_name, self.notes = session, notes
        meta = session_metadata(c, "*" if self.all_rigs else self.rig, session, notes, c["recorder.log_time"])
        hb = 1.0 / c["runtime.heartbeat_hz"] if "runtime.heartbeat_hz" in c else 0.5
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            self.writer = McapWriter(p, metadata=meta, chunk_size=c["recorder.chunk_size_bytes"],
                                     compression=None if c["recorder.compression"] == "none" else c["recorder.compression"],
                                     flush_interval_s=max(0.05, c["recorder.max_loss_s"] - hb),
                                     zstd_level=c["recorder.zstd_level"], foxglove=c["recorder.foxglove"])
        except OSError as e:
            self.writer = None
            self.path = str(p)
            self.error = f"{p}: cannot record: {os.strerror(e.errno) if e.errno else e}"
            self.set_state("error", self.error)
            self._announce(ok=False, reason=self.error, request_id=request_id)
            return False
        self.path = str(p)
        self.error = ""
        self.written = 0
        self.started_wall = time.time()
        self.tally = sessions.Tally()
        self.set_state("ok", "")
        self.log.info("recording %s to %s", self.pattern, p)
        self._announce(ok=True, request_id=request_id)
        return True

    def stop(self, request_id: str = "") -> str:
        """Finalise the file (summary and index); returns its path."""
        w, self.writer = self.writer, None
        if w is None:
            return self.path
        try:
            w.add_metadata("session_end", {
                "stopped_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "written": str(w.messages),
                "received": json.dumps(self.recv, sort_keys=True),
                "publisher_counters": json.dumps(self.last_pub, sort_keys=True),
                "lost_disk": str(self.lost_disk)})
            w.add_metadata("session_summary", {k: v if isinstance(v, str) else json.dumps(v)
                                               for k, v in self._summary(w).items()})
            w.close()
        except OSError as e:
            self.writer = w
            self._disk_error(e)
            return self.path
        self._write_summary(w)
        self.log.info("recording finished: %s (%d messages)", self.path, w.messages)
        self._announce(ok=True, request_id=request_id)
        return self.path

    def _announce(self, ok: bool = True, reason: str = "", request_id: str | None = None) -> None:
        if request_id is not None:
            self._last = (request_id, ok, reason)
        pending = getattr(self, "_audit_after", None)
        if pending is not None and request_id == pending[0].request_id:
            self._audit_after = None
            self._audit_control(pending[0], pending[1], ok, reason)
        rid, lok, lreason = self._last
        try:
            size = os.path.getsize(self.path) if self.writer is not None else 0
        except OSError:
            size = 0
        try:
            self._state_pub.put({"recording": self.writer is not None, "session": self.session_name,
                                 "notes": self.notes, "path": self.path,
                                 "messages": self.writer.messages if self.writer is not None else self.written,
                                 "bytes": size, "started_wall": self.started_wall, "error": self.error,
                                 "last_request": rid, "last_ok": lok, "last_reason": lreason,
                                 "wall_time": time.time(), "free_gb": round(self.free_gb, 4),
                                 "warning": self.warning})
        except Exception:  # noqa: BLE001 - a state message is best effort
            pass

    # ------------------------------------------------------------ heartbeat
    def counters(self) -> dict[str, float]:
        w = self.writer
        if w is not None:  # a quiet bus still gets its last messages to disk within the loss bound
            try:
                w.flush_if_due()
            except OSError as e:
                self._disk_error(e)
        why = self.check_disk()
        if why and self.writer is not None:      # stop and finalise while there is room for the summary
            self.stop()
            self.error = f"{self.path}: recording stopped and finalised: {why}"
            self.set_state("error", self.error)
            self.log.warning("%s", self.error)
            self._announce(ok=False, reason=self.error, request_id="")
        self._announce()
        out = {f"recv.{k}": float(v) for k, v in self.recv.items()}
        out.update(written=float(self.written), lost_disk=float(self.lost_disk), free_gb=self.free_gb,
                   disk_warning=1.0 if self.warning else 0.0,
                   recording=1.0 if self.writer is not None else 0.0, control_rejected=float(self.control_rejected))
        if self.writer is not None:
            try:
                out["bytes"] = float(os.path.getsize(self.path))
            except OSError:
                pass
        return out

    def close(self) -> None:
        """Write what the bus has already received (bounded: 2 s), then finalise the file."""
        if self.writer is not None:
            deadline = time.monotonic() + 2.0
            try:
                while self.bus.backlog() > 0 and time.monotonic() < deadline:
                    self.bus.poll(0.0)
            except Exception:  # noqa: BLE001 - finalising the file matters more
                pass
        self.stop()
