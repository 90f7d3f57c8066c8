"""A small typed wrapper over zenoh-python 1.x (ARCHITECTURE.md, principle 3).

* Sessions open in peer mode by default, or client mode against a router
  (``bus.mode``, ``bus.connect``); :meth:`Bus.close` always closes them.
* Messages are msgspec Structs, JSON on the wire; the type of a key comes from
  the topic map.
* Zenoh delivers samples on its own threads.  The bus only enqueues the raw
  bytes there; decoding and handlers run on the service's thread (:meth:`Bus.poll`),
  so services never need locks.  A payload that does not decode is counted,
  logged at most once per topic per second, and dropped.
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


def encode(msg: Any) -> bytes:
    return _encoder.encode(msg)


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


class Publisher:
    def __init__(self, bus: "Bus", key: str, reliable: bool):
        self.key = key
        self._bus = bus
        cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
        self._pub = bus.session.declare_publisher(
            key, congestion_control=cc,
            reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT)
        self.count = 0

    def put(self, msg: Any) -> None:
        self._pub.put(encode(msg))
        self.count += 1

    def put_raw(self, payload: bytes) -> None:
        self._pub.put(payload)
        self.count += 1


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
        reliable = topics.TOPICS[name].reliable if name in topics.TOPICS else True
        return Publisher(self, self.key(name, rig), reliable)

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
        self._handlers.append((handler, decoder, raw))
        q = self._q

        def on_sample(sample: zenoh.Sample, _i=idx) -> None:
            q.put((_i, str(sample.key_expr), sample.payload.to_bytes()))

        self._subs.append(self.session.declare_subscriber(key_expr, on_sample))

    def poll(self, timeout: float | None = 0.0, max_items: int = 10_000) -> int:
        """Dispatch queued samples; wait up to ``timeout`` s for the first. Returns how many ran."""
        n = 0
        try:
            item = self._q.get(timeout=timeout) if timeout else self._q.get_nowait()
        except queue.Empty:
            return 0
        while True:
            self.dispatch(*item)
            n += 1
            if n >= max_items:
                break
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                break
        return n

    def dispatch(self, idx: int, key: str, payload: bytes) -> None:
        handler, decoder, raw = self._handlers[idx]
        self.received[key] += 1
        if raw:
            handler(key, payload)
            return
        try:
            msg = decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError, UnicodeDecodeError) as e:
            self.drops.drop(key, str(e)[:200])
            return
        handler(msg)

    def backlog(self) -> int:
        return self._q.qsize()
