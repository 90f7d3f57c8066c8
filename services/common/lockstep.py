"""Batch mode: the same nodes composed in one process, in lockstep (ARCHITECTURE.md, principle 1).

:class:`LocalBus` has the :class:`~services.common.bus.Bus` interface but
delivers in-process, first in first out, with no encoding.  :func:`run_batch`
advances the ticking node (the rig) one step at a time and drains every message
that step causes before the next, so a batch run is deterministic for a seed
and as fast as the code allows.
"""
from __future__ import annotations

import math
from collections import defaultdict, deque
from typing import Any, Callable, Iterable

import zenoh

from schemas import topics
from services.common.bus import encode
from services.common.config import Config
from services.common.runtime import Node


class _LocalPublisher:
    def __init__(self, bus: "LocalBus", key: str):
        self.key = key
        self._bus = bus
        self.count = 0

    def put(self, msg: Any) -> None:
        self.count += 1
        self._bus._queue.append((self.key, msg))


class _Drops:
    total = 0
    counts: dict = {}


class LocalBus:
    def __init__(self, rig: str = topics.DEFAULT_RIG, on_message: Callable[[str, Any], None] | None = None):
        self.rig = rig
        self.on_message = on_message
        self.tap: list | None = None      # when a list, drain() appends every (key, msg) it delivers
        self.drops = _Drops()
        self._queue: deque = deque()
        self._subs: dict[str, list[Callable]] = defaultdict(list)
        self._raw: list[tuple[zenoh.KeyExpr, Callable]] = []
        self._raw_cache: dict[str, list[Callable]] = {}

    def key(self, name: str, rig: str | None = None) -> str:
        return topics.key(rig or self.rig, name)

    def publisher(self, name: str, rig: str | None = None) -> _LocalPublisher:
        return _LocalPublisher(self, self.key(name, rig))

    def subscribe(self, name: str, handler: Callable[[Any], None], rig: str | None = None, msg_type=None) -> None:
        self._subs[self.key(name, rig)].append(handler)

    def subscribe_raw(self, key_expr: str, handler: Callable[[str, bytes], None]) -> None:
        self._raw.append((zenoh.KeyExpr(key_expr), handler))
        self._raw_cache.clear()

    def _raw_for(self, key: str) -> list[Callable]:
        hs = self._raw_cache.get(key)
        if hs is None:
            ke = zenoh.KeyExpr(key)
            hs = self._raw_cache[key] = [h for pat, h in self._raw if pat.intersects(ke)]
        return hs

    def drain(self) -> int:
        n = 0
        q = self._queue
        pop, subs, tap, on_message = q.popleft, self._subs, self.tap, self.on_message
        while q:
            item = pop()
            key, msg = item
            n += 1
            if tap is not None:
                tap.append(item)
            if on_message is not None:
                on_message(key, msg)
            for h in subs.get(key, ()):
                h(msg)
            if self._raw:
                raw = self._raw_for(key)
                if raw:
                    payload = encode(msg)
                    for h in raw:
                        h(key, payload)
        return n

    def poll(self, timeout: float | None = 0.0, max_items: int = 0) -> int:
        return self.drain()

    def backlog(self) -> int:
        return len(self._queue)

    def close(self) -> None:
        pass


def build_nodes(node_classes: Iterable[type[Node]], cfg: Config, bus: LocalBus) -> list[Node]:
    nodes = [cls(bus, cfg, strict=True) for cls in node_classes]
    for n in nodes:
        n.setup()
    return nodes


def run_batch(node_classes: Iterable[type[Node]], cfg: Config, *, until: Callable[[list[Node]], bool],
              on_message: Callable[[str, Any], None] | None = None, heartbeats: bool = True,
              on_step: Callable[[list[Node]], None] | None = None,
              on_messages: Callable[[list[Node], list[tuple[str, Any]]], None] | None = None) -> list[Node]:
    """Run nodes in lockstep until ``until(nodes)`` is true; returns the nodes (for their counters).

    One step = every ticking node ticks once at the fastest ``tick_hz``, then
    every message is delivered.  Heartbeats go out on ``status/{service}`` every
    ``1/runtime.heartbeat_hz`` of simulated time, as they would live.
    ``on_message(key, msg)`` sees each message as it is delivered; ``on_messages(nodes, items)``
    gets the step's ``(key, msg)`` items in delivery order once per step (cheaper: one call per
    step, e.g. to record them in bulk; the list is reused, so copy what you keep).
    """
    bus = LocalBus(cfg["bus.rig"], on_message)
    batch: list = []
    if on_messages is not None:
        bus.tap = batch
    nodes = build_nodes(node_classes, cfg, bus)
    tickers = [n for n in nodes if n.tick_hz]
    if not tickers:
        raise ValueError("run_batch needs a ticking node (the rig)")
    dt = 1.0 / max(n.tick_hz for n in tickers)
    hb_every = max(1, round(1.0 / cfg["runtime.heartbeat_hz"] / dt))
    status_pubs = {n.name: bus.publisher(f"status/{n.name}") for n in nodes} if heartbeats else {}
    step = 0
    try:
        while not until(nodes):
            for n in tickers:
                n.tick()
            bus.drain()
            step += 1
            if heartbeats and step % hb_every == 0:
                for n in nodes:
                    st = n.status(rate_hz=n.handled / (hb_every * dt), lateness_ms=0.0)
                    n.handled = 0
                    status_pubs[n.name].put(st)
                bus.drain()
            if on_messages is not None:
                on_messages(nodes, batch)
                batch.clear()
            if on_step is not None:
                on_step(nodes)
    finally:
        for n in nodes:
            n.close()
    return nodes


def sim_time(nodes: list[Node]) -> float:
    ts = [n.last_t for n in nodes if not math.isnan(n.last_t)]
    return max(ts) if ts else 0.0
