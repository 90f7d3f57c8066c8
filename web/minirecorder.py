"""A minimal recorder service, speaking the dashboard's recording control (:mod:`web.recording`).

Stands in until ``services/recorder`` implements the same control; run it as
``python -m web.minirecorder [--connect ENDPOINT] [--rig R] [--dir DIR]``.  It records every key
``swingsafe/{rig}/**`` to ``DIR/<session>-<UTC time>.mcap`` with receive wall time as log time
(the live-recording convention of ``mcap_io``), with the session name and notes as metadata.
A write error (disk full) stops the recording, keeps what was flushed, and is reported in
``recorder/state.error`` and in the heartbeat.
"""
from __future__ import annotations

import argparse
import errno
import logging
import sys
import time
from pathlib import Path

import msgspec

from schemas import topics
from schemas.messages import ParamSet
from services.common.config import Config
from services.common.mcap_io import McapWriter
from services.common.runtime import Node, run_live
from web.recording import CONTROL_KEY, RecorderState, control_key, safe_session_name, state_key

_dec = msgspec.json.Decoder(ParamSet)
_enc = msgspec.json.Encoder()


class MiniRecorderNode(Node):
    name = "recorder"
    tick_hz = 2.0
    out_dir = Path("recordings")

    def setup(self) -> None:
        self.out_dir = Path(self.cfg["dashboard.recordings_dir"])
        self.writer: McapWriter | None = None
        self.st = RecorderState()
        self.state_pub = self.bus.session.declare_publisher(state_key(self.rig))
        self.subscribe_raw(control_key(self.rig), self.on_control)
        self.subscribe_raw(topics.key(self.rig, "**"), self.on_sample)
        self.publish_state()

    def publish_state(self) -> None:
        self.st.wall_time = time.time()
        self.state_pub.put(_enc.encode(self.st))

    def on_control(self, key: str, payload: bytes) -> None:
        try:
            req = _dec.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError) as e:
            self.st.last_ok, self.st.last_reason = False, f"undecodable control: {e}"
            self.publish_state()
            return
        reason = self.verifier.check(req)
        if not reason and req.key != CONTROL_KEY:
            reason = f"not a recorder control ({req.key})"
        cmd = req.value.get("cmd") if isinstance(req.value, dict) else None
        if not reason:
            if cmd == "start":
                reason = self.start(str(req.value.get("session", "")), str(req.value.get("notes", "")),
                                    req.session)
            elif cmd == "stop":
                reason = self.stop()
            else:
                reason = f"unknown command {cmd!r}"
        self.st.last_request = req.request_id
        self.st.last_ok, self.st.last_reason = not reason, reason
        if reason:
            self.log.warning("refused recorder control %r: %s", cmd, reason)
        self.publish_state()

    def start(self, session: str, notes: str, who: str) -> str:
        if self.writer is not None:
            return f"already recording {self.st.session}"
        name = safe_session_name(session)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            path = self.out_dir / f"{name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap"
            self.writer = McapWriter(path, metadata={"session": {"name": session, "notes": notes, "rig": self.rig,
                                                                 "dashboard_session": who,
                                                                 "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}},
                                     flush_interval_s=1.0)
        except OSError as e:
            self.st.error = _oserror(e)
            self.set_state("error", self.st.error)
            return self.st.error
        self.st = RecorderState(recording=True, session=session, notes=notes, path=str(path),
                                started_wall=time.time())
        self.set_state("ok")
        self.log.info("recording %s to %s", session, path)
        return ""

    def stop(self) -> str:
        if self.writer is None:
            return "not recording"
        w, self.writer = self.writer, None
        try:
            w.close()
        except OSError as e:
            self.st.error = _oserror(e)
        self.st.recording = False
        self.log.info("stopped %s (%d messages)", self.st.path, self.st.messages)
        return ""

    def on_sample(self, key: str, payload: bytes) -> None:
        w = self.writer
        if w is None or "/recorder/" in key:
            return
        try:
            w.write(key, payload, time.time_ns())
        except OSError as e:
            self.writer = None
            self.st.recording = False
            self.st.error = _oserror(e)
            self.set_state("error", self.st.error)
            try:
                w.close()
            except Exception:  # noqa: BLE001 - the disk is already failing
                pass
            self.publish_state()
            return
        self.st.messages += 1
        self.st.bytes += len(payload)

    def tick(self) -> None:
        if self.writer is not None:
            try:
                self.writer.flush()
            except OSError as e:
                self.on_sample_error(e)
        self.publish_state()

    def on_sample_error(self, e: OSError) -> None:
        self.writer = None
        self.st.recording = False
        self.st.error = _oserror(e)
        self.set_state("error", self.st.error)

    def counters(self):
        return {"recording": float(self.writer is not None), "messages": float(self.st.messages)}

    def close(self) -> None:
        if self.writer is not None:
            self.stop()
        self.state_pub.undeclare()


def _oserror(e: OSError) -> str:
    if e.errno == errno.ENOSPC:
        return f"disk full: {e.filename or ''} {e.strerror}".strip()
    return f"{type(e).__name__}: {e}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m web.minirecorder")
    ap.add_argument("--connect", default="")
    ap.add_argument("--rig", default="sim0")
    ap.add_argument("--dir", default="recordings")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s recorder %(levelname)s %(message)s")
    sets = [f"bus.rig={a.rig}", f"dashboard.recordings_dir={a.dir}"]
    if a.connect:
        sets += ["bus.mode=client", f"bus.connect={a.connect}"]
    return run_live(MiniRecorderNode, Config.load(None, sets))


if __name__ == "__main__":
    sys.exit(main())
