"""What the dashboard takes from the bus: subscriptions per rig, decoding, and the drain into its view.

Zenoh callbacks only queue bytes (their threads must not block); :meth:`Inbound._drain` runs on
the node's thread at each tick and feeds :class:`web.state.LabView`, the tuning panel, the
recorder line and the audit display.  A mixin of :class:`web.dashboard.DashboardNode`.
"""
from __future__ import annotations

import math
import queue
import time

import msgspec
import zenoh

from schemas import topics
from schemas.messages import (AuditEntry, EstimateBatch, EstimateLeg, GaitEvent, ParamState, PlanBounds,
                              PlanTrajectory, PredictHip, Status, TruthBatch, TruthLeg, TruthTrip)
from web.recording import RecorderState, feed

POSE = ("estimate/leg", "truth/leg")
POSE_BATCH = {"estimate/leg": "estimate/batch", "truth/leg": "truth/batch"}   # what carries each, live
EVENTS = ("gait/events", "truth/trips", "predict/hip", "plan/trajectory", "plan/bounds")
DECODERS = {n: msgspec.json.Decoder(t) for n, t in {
    "estimate/leg": EstimateLeg, "truth/leg": TruthLeg, "gait/events": GaitEvent, "truth/trips": TruthTrip,
    "predict/hip": PredictHip, "plan/trajectory": PlanTrajectory, "plan/bounds": PlanBounds,
    "params": ParamState, "recorder": RecorderState, "estimate/batch": EstimateBatch,
    "truth/batch": TruthBatch}.items()}

DECODERS["audit"] = msgspec.json.Decoder(AuditEntry)
_status_dict = msgspec.json.Decoder(dict)


def decode_status(payload: bytes) -> Status:
    """A heartbeat; its ``t`` is NaN before a service's first input, which JSON carries as null."""
    d = _status_dict.decode(payload)
    if d.get("t") is None:
        d["t"] = math.nan
    return msgspec.convert(d, Status)


def _nan_for_null(x):
    if isinstance(x, list):
        return [math.nan if v is None else _nan_for_null(v) for v in x]
    if isinstance(x, dict):
        return {k: _nan_for_null(v) for k, v in x.items()}
    return x


def decode(name: str, payload: bytes):
    """Strict decode; on failure, once more with JSON null read as NaN (NaN goes on the wire as null)."""
    try:
        return DECODERS[name].decode(payload)
    except msgspec.ValidationError:
        if name in POSE:
            raise
        return msgspec.convert(_nan_for_null(_status_dict.decode(payload)), DECODERS[name].type)


class _Latest:
    """Newest payload of a 1 kHz topic, written by zenoh's thread, read by the node's."""
    __slots__ = ("seq", "payload", "wall", "kept")

    def __init__(self) -> None:
        self.seq, self.payload, self.wall, self.kept = 0, b"", math.nan, -math.inf


class Inbound:
    """The bus side of the dashboard node (needs ``self.bus``, ``self.q``, ``self.view`` ...)."""

    def _subscribe(self, rig: str) -> None:
        s = self.bus.session
        q = self.q
        for name in POSE:
            lat = self.latest[name]

            def on_pose(sample, _n=name, _l=lat):
                _l.seq += 1
                _l.payload = sample.payload.to_bytes()
                _l.wall = time.time()
                q.put((_n, _l.payload, _l.wall, _l.seq))    # a batch: 100 Hz
            self._subs.append(s.declare_subscriber(topics.key(rig, POSE_BATCH[name]), on_pose))
        for name in EVENTS:
            self._subs.append(s.declare_subscriber(
                topics.key(rig, name), lambda smp, _n=name: q.put((_n, smp.payload.to_bytes(), time.time(), 0))))
        for group, pattern in (("status", "status/*"), ("params", "params/*"), ("recorder", "recorder/state"),
                               ("audit", "audit/*")):
            self._subs.append(s.declare_subscriber(
                topics.key(rig, pattern), lambda smp, _g=group: q.put((_g, smp.payload.to_bytes(), time.time(), 0))))
        self._subs.append(s.liveliness().declare_subscriber(
            topics.key(rig, "alive/*"),
            lambda smp: q.put(("alive", str(smp.key_expr), time.time(), int(smp.kind == zenoh.SampleKind.PUT))),
            history=True))
        self._query_params(rig)

    def _query_params(self, rig: str) -> None:
        def on_reply(reply, _q=self.q):
            if reply.ok is not None:
                _q.put(("params", reply.ok.payload.to_bytes(), time.time(), 0))
        try:
            self.bus.session.get(topics.key(rig, "params/*"), on_reply, timeout=2.0)
        except Exception as e:  # noqa: BLE001 - a failed query is retried later
            self.log.warning("params query failed: %s", e)

    def _unsubscribe(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass
        self._subs.clear()

    def _publisher(self, key: str):
        p = self._pubs.get(key)
        if p is None:
            p = self._pubs[key] = self.bus.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        return p

    def _drain(self) -> int:
        v = self.view
        n = 0
        while True:
            try:
                name, payload, wall, seq = self.q.get_nowait()
            except queue.Empty:
                break
            n += 1
            try:
                if name == "alive":
                    v.on_alive(payload.rsplit("/", 1)[-1], bool(seq), wall)
                    if seq:
                        self._next["query"] = 0.0     # a service (re)appeared: ask for its values
                    continue
                msg = (decode_status(payload) if name == "status" else
                       decode(POSE_BATCH[name], payload) if name in POSE else decode(name, payload))
            except (msgspec.DecodeError, msgspec.ValidationError, KeyError) as e:
                self.bus.drops.drop(name, str(e)[:200])
                if name in POSE:          # counted once: not again as the newest batch below
                    self.fed_seq[name] = max(self.fed_seq[name], seq)
                continue
            if name in POSE:
                self.fed_seq[name] = max(self.fed_seq[name], seq)
                self._feed_poses(name, msg.samples, wall)
            elif name == "status":
                v.on_status(msg, wall)
            elif name == "params":
                self.tuning.on_state(msg)
            elif name == "recorder":
                self.rec_state, self.rec_state_wall = msg, wall
                self.controls.show_recorder(msg)
            elif name == "audit":
                if msg.source != "dashboard":          # ours are shown as they are written
                    self.login.note(msg)
            else:
                feed(v, name, msg)
            self.handled += 1
        for name in POSE:          # the newest pose is always drawn, even between kept samples
            lat = self.latest[name]
            seq, payload, wall = lat.seq, lat.payload, lat.wall
            if seq > self.fed_seq[name] and payload:
                self.fed_seq[name] = seq
                try:
                    msg = DECODERS[POSE_BATCH[name]].decode(payload)
                except (msgspec.DecodeError, msgspec.ValidationError) as e:
                    self.bus.drops.drop(name, str(e)[:200])
                    continue
                self._feed_poses(name, msg.samples, wall)
        return n

    def _feed_poses(self, name: str, samples: list, wall: float) -> None:
        """A batch's samples: the newest always, the others kept at ``dashboard.history_hz`` of rig time."""
        v = self.view
        gap = self._history_gap
        kept = self._kept_t
        for m in samples:
            self.rx[name] += 1
            keep = m is samples[-1] or m.t - kept.get(name, -math.inf) >= gap
            if not keep:
                continue
            if name == "estimate/leg":
                v.on_estimate(m, wall, keep=True)
            else:
                v.on_truth(m)
            kept[name] = m.t
