"""A small typed wrapper over zenoh-python 1.x (ARCHITECTURE.md, principle 3).

* Sessions open in peer mode by default, or client mode against a router
  (``bus.mode``, ``bus.connect``); :meth:`Bus.close` always closes them.
* Messages are msgspec Structs, JSON on the wire; the type of a key comes from
  the topic map.
* Zenoh delivers samples on its own threads.  The bus only enqueues the raw
  bytes there (one tuple per sample, the key string made once per subscription
  unless it has wildcards); decoding and handlers run on the service's thread
  (:meth:`Bus.poll`), so services never need locks.  A payload that does not
  decode is counted, logged at most once per topic per second, and dropped.
* Every session stamps its puts with its clock (zenoh ``timestamping``), so a
  subscriber sees when a sample was published (``bench/bench_lab.py`` times each
  hop of the pipeline with it).
* The control path (sensors, ground truth, estimate, forecast, plan, gait events) is
  published at zenoh priority ``interactive_high``; the planner's bounds and the trip
  records at ``data_low``, the rest (heartbeats, parameters) at ``data``: a burst of
  them never queues ahead of a sensor sample or a plan.  (Not
  ``express``: it gave nothing measurable in ping-pong tests here, zenoh sends at once
  when the link is free, and express gives up batching when the link is backed up.)
* Typed subscribers' callbacks run on the zenoh thread that read the link (:func:`_direct`),
  so the samples of one publisher reach :meth:`Bus.poll` in the order they were published.
"""
from __future__ import annotations

import json
import logging
import queue
import time
from collections import defaultdict
from typing import Any, Callable

import msgspec
import zenoh

from schemas import topics

log = logging.getLogger("swingsafe.bus")

from services.common.codec import ENCODER as _encoder  # noqa: E402


_encode = _encoder.encode


def encode(msg: Any) -> bytes:
    return _encode(msg)


def zenoh_config(mode: str = "peer", connect: str | list[str] = "", listen: str | list[str] = "",
                 config_file: str = "", multicast: bool = False) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    for name, value in (("connect", connect), ("listen", listen)):
        eps = [e.strip() for e in value.split(",")] if isinstance(value, str) else list(value)
        eps = [e for e in eps if e]
        if eps:
            conf.insert_json5(f"{name}/endpoints", json.dumps(eps))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    if conf.get_json("timestamping/enabled") in ("null", ""):
        # each put carries its publisher's clock (unless the file decides otherwise)
        conf.insert_json5("timestamping/enabled", "true")
    if mode == "client":
        # keep retrying the router for ever so a restarted router is rejoined by itself
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        # retry at least once a second, so a restarted router is rejoined within a few seconds
        conf.insert_json5("connect/retry", '{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}')
    return conf


def open_router(listen: str | list[str], config_file: str = "") -> zenoh.Session:
    """The embedded router: a zenoh session in router mode (``swingsafe up``)."""
    return zenoh.open(zenoh_config("router", listen=listen, config_file=config_file))


class _DropLog:
    """Counts undecodable payloads per topic; logs each topic at most once a second."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = defaultdict(int)
        self._last: dict[str, float] = {}

    def drop(self, key: str, why: str) -> None:
        self.counts[key] += 1
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= 1.0:
            self._last[key] = now
            log.warning("dropped payload on %s (%d so far): %s", key, self.counts[key], why)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


# zenoh priority by topic: the control loop (with ground truth, which a planner or the predictor may take
# as the pose, and the gait events, which must keep their order with the samples) first; then heartbeats
# and parameters; the planner's bounds (the largest messages) and the trip records last
CONTROL_GROUPS = ("sensors", "estimate", "predict", "plan/trajectory", "gait", "truth/leg")


def qos_for(name: str) -> dict:
    """Publisher options of a topic name (after ``swingsafe/{rig}/``)."""
    t = topics.TOPICS.get(name)
    reliable = t.reliable if t is not None else True
    control = any(name == g or name.startswith(g + "/") for g in CONTROL_GROUPS)
    if control:
        prio = zenoh.Priority.INTERACTIVE_HIGH
    elif name in ("plan/bounds", "truth/trips"):
        prio = zenoh.Priority.DATA_LOW
    else:
        prio = zenoh.Priority.DATA
    return {"congestion_control": zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
            "reliability": zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
            "priority": prio}


class Publisher:
    def __init__(self, bus: "Bus", key: str, reliable: bool, qos: dict | None = None):
        self.key = key
        self._bus = bus
        if qos is None:
            qos = {"congestion_control": zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
                   "reliability": zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT}
        self._pub = bus.session.declare_publisher(key, **qos)
        self._put = self._pub.put
        self.count = 0

    def put(self, msg: Any) -> None:
        self._put(_encode(msg))
        self.count += 1

    def put_raw(self, payload: bytes) -> None:
        self._put(payload)
        self.count += 1


def _direct(callback: Callable) -> Any:
    """``callback`` run on the zenoh thread that received the sample, not on a thread of its own.

    zenoh-python runs a plain callable on a Python thread per subscription: every sample then
    wakes one more thread, and the subscriptions' threads race for the GIL, so a service sees
    its topics out of the order they were published in (by tens of milliseconds when it is
    busy).  Run directly, the callbacks of one link keep the wire's order and cost one wake-up
    less; the price is that a service whose own thread cannot keep up reads its link more
    slowly (the samples wait in the socket, not in the process), which is right for the control
    path and wrong for a recorder of everything (raw subscriptions are not direct).
    (``indirect=False`` is marked unstable in zenoh-python 1.x; without it, the plain callable.)
    """
    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except (AttributeError, TypeError):
        return callback


class Bus:
    """One zenoh session for one service; handlers run in :meth:`poll`."""

    def __init__(self, session: zenoh.Session, rig: str = topics.DEFAULT_RIG, name: str = ""):
        self.session = session
        self.rig = rig
        self.name = name
        self.drops = _DropLog()
        self.received: dict[str, int] = defaultdict(int)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._subs: list = []
        self._handlers: list[tuple[Callable, Any, bool]] = []
        self._decoders: dict[type, msgspec.json.Decoder] = {}
        self._closed = False

    @classmethod
    def from_config(cls, cfg, name: str = "") -> "Bus":
        conf = zenoh_config(cfg["bus.mode"], cfg["bus.connect"], cfg["bus.listen"],
                            cfg["bus.config_file"], cfg["bus.multicast_scouting"])
        return cls(zenoh.open(conf), cfg["bus.rig"], name)

    # -- context manager: sessions are always closed
    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass
        self.session.close()

    def key(self, name: str, rig: str | None = None) -> str:
        return topics.key(rig or self.rig, name)

    def publisher(self, name: str, rig: str | None = None) -> Publisher:
        q = qos_for(name)
        return Publisher(self, self.key(name, rig), q["reliability"] == zenoh.Reliability.RELIABLE, q)

    def _decoder(self, tp: type) -> msgspec.json.Decoder:
        d = self._decoders.get(tp)
        if d is None:
            d = self._decoders[tp] = msgspec.json.Decoder(tp)
        return d

    def subscribe(self, name: str, handler: Callable[[Any], None], rig: str | None = None,
                  msg_type: type | None = None) -> None:
        """Typed subscription: ``handler(msg)`` with the decoded Struct, on the polling thread."""
        tp = msg_type or topics.type_for(name)
        self._declare(self.key(name, rig), handler, self._decoder(tp), False)

    def subscribe_raw(self, key_expr: str, handler: Callable[[str, bytes], None]) -> None:
        """Raw subscription on any key expression: ``handler(key, payload)`` (the recorder)."""
        self._declare(key_expr, handler, None, True)

    def _declare(self, key_expr: str, handler, decoder, raw: bool) -> None:
        idx = len(self._handlers)
        self._handlers.append((handler, decoder.decode if decoder is not None else None, raw))
        put = self._q.put        # runs on zenoh's thread: as little Python as possible

        if any(c in key_expr for c in "*$"):
            def on_sample(sample: zenoh.Sample, _i=idx) -> None:
                put((_i, str(sample.key_expr), sample.payload.to_bytes()))
        else:                    # one key: the string is made once, not per sample
            def on_sample(sample: zenoh.Sample, _i=idx, _k=key_expr) -> None:
                put((_i, _k, sample.payload.to_bytes()))

        # typed subscriptions (the control path) in the wire's order; raw ones (the recorder, which takes
        # everything and may fall behind) on zenoh-python's own thread, whose queue never backs up the link
        self._subs.append(self.session.declare_subscriber(key_expr, on_sample if raw else _direct(on_sample)))

    def wake(self) -> None:
        """Make a waiting :meth:`poll` return now (safe from a signal handler or another thread)."""
        self._q.put(None)

    def poll(self, timeout: float | None = 0.0, max_items: int = 10_000, until: float | None = None) -> int:
        """Dispatch queued samples; wait up to ``timeout`` s for the first. Returns how many ran.

        Stops after ``max_items``, or once ``time.monotonic()`` passes ``until`` (a ticking node's
        next deadline), whichever comes first; the rest stay queued for the next call.
        """
        q = self._q
        try:
            item = q.get(timeout=timeout) if timeout else q.get_nowait()
        except queue.Empty:
            return 0
        n = 0
        dispatch = self.dispatch
        clock = time.monotonic
        while True:
            if item is not None:
                dispatch(*item)
                n += 1
                if n >= max_items or (until is not None and clock() >= until):
                    break
            try:
                item = q.get_nowait()
            except queue.Empty:
                break
        return n

    def dispatch(self, idx: int, key: str, payload: bytes) -> None:
        handler, decode, raw = self._handlers[idx]
        self.received[key] += 1
        if raw:
            handler(key, payload)
            return
        try:
            msg = decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError) as e:
            self.drops.drop(key, str(e)[:200])
            return
        handler(msg)

    def backlog(self) -> int:
        return self._q.qsize()
