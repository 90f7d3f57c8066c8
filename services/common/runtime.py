"""The node runtime: the one way a service runs (ARCHITECTURE.md, principle 1).

A :class:`Node` is the thin shell around one pure object.  It declares its
publishers and subscriptions in :meth:`Node.setup` and reacts to messages,
using rig time from the messages.  The same node runs

* **live** — :func:`run_live`: one OS process, a zenoh :class:`~services.common.bus.Bus`,
  a drift-free periodic loop for nodes with ``tick_hz``, a 2 Hz heartbeat on
  ``status/{service}``, a liveliness token, signed parameter updates, and clean
  shutdown on SIGINT/SIGTERM;
* **batch** — :func:`services.common.lockstep.run_batch`: in one process, in lockstep.
"""
from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from schemas import topics
from schemas.messages import ParamAck, ParamSet, ParamState, Status
from services.common.auth import RequestVerifier, lab_secret
from services.common.config import Config, ConfigError


class Node:
    """Base of every service shell."""

    name: str = "node"
    tick_hz: float | None = None

    def __init__(self, bus, cfg: Config, *, strict: bool = False, verifier: RequestVerifier | None = None):
        self.bus = bus
        self.cfg = cfg.copy()
        self.rig: str = bus.rig
        self.log = logging.getLogger(f"swingsafe.{self.name}")
        self.strict = strict                      # batch: handler errors propagate
        self.state = "ok"
        self.state_why = ""
        self.last_t = math.nan                    # newest rig time seen
        self.handled = 0
        self.errors = 0
        self.last_error = ""
        self._pubs: dict[tuple[str, str | None], Any] = {}
        self.verifier = verifier or RequestVerifier(lab_secret())
        self._params_pub = None

    # ---------------------------------------------------------- for subclasses
    def setup(self) -> None:
        """Declare publishers and subscriptions."""

    def tick(self) -> None:
        """Periodic work, for nodes with ``tick_hz``."""

    def counters(self) -> dict[str, float]:
        return {}

    def on_params(self, changed: dict[str, Any]) -> None:
        """Called after live-tuned keys of this service were validated and applied."""

    def close(self) -> None:
        """Release resources (files, simulators)."""

    # ---------------------------------------------------------- helpers
    def publisher(self, name: str, rig: str | None = None):
        k = (name, rig)
        if k not in self._pubs:
            self._pubs[k] = self.bus.publisher(name, rig)
        return self._pubs[k]

    def subscribe(self, name: str, handler: Callable[[Any], None], rig: str | None = None) -> None:
        self.bus.subscribe(name, self._guard(handler), rig)

    def subscribe_raw(self, key_expr: str, handler: Callable[[str, bytes], None]) -> None:
        self.bus.subscribe_raw(key_expr, self._guard(handler))

    def set_state(self, state: str, why: str = "") -> None:
        if (state, why) != (self.state, self.state_why):
            (self.log.warning if state != "ok" else self.log.info)("state %s: %s", state, why)
        self.state, self.state_why = state, why

    def _guard(self, handler: Callable) -> Callable:
        """Track rig time and, live, keep a handler's exception from killing the service."""

        def run(*args):
            self.handled += 1
            t = getattr(args[0], "t", None) if len(args) == 1 else None
            if t is not None and isinstance(t, float) and math.isfinite(t):
                if not (t <= self.last_t):  # also true when last_t is NaN
                    self.last_t = t
            if self.strict:
                return handler(*args)
            try:
                return handler(*args)
            except Exception as e:  # noqa: BLE001 - a bad message must not kill a service
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"[:300]
                self.log.exception("handler failed")
                return None

        run.__name__ = getattr(handler, "__name__", "handler")
        return run

    # ---------------------------------------------------------- parameters
    def owned_params(self) -> dict[str, Any]:
        reg = self.cfg._reg
        return {k: v for k, v in self.cfg.items() if reg[k].tunable and reg[k].owner == self.name}

    def param_state(self, ack: ParamAck | None = None) -> ParamState:
        return ParamState(service=self.name, values=self.owned_params(), ack=ack, wall_time=time.time())

    def start_params(self) -> None:
        self._params_pub = self.bus.publisher(f"params/{self.name}")
        self.subscribe(f"params/{self.name}/set", self.handle_param_set)
        self._params_pub.put(self.param_state())

    def handle_param_set(self, req: ParamSet) -> ParamAck:
        """Verify who asked, then validate and apply: a refused request changes nothing."""
        reason = self.verifier.check(req)
        value = None
        if not reason:
            try:
                p = self.cfg.param(req.key)
                if not p.tunable or p.owner != self.name:
                    raise ConfigError(f"{req.key} is not live-tunable on {self.name}")
                value = self.cfg.set(req.key, req.value)
                self.on_params({req.key: value})
            except ConfigError as e:
                reason = str(e)
        ack = ParamAck(request_id=req.request_id, key=req.key, ok=not reason, reason=reason,
                       value=self.cfg[req.key] if req.key in self.cfg._reg else None)
        if reason:
            self.log.warning("refused parameter %s=%r: %s", req.key, req.value, reason)
        if self._params_pub is not None:
            self._params_pub.put(self.param_state(ack))
        return ack

    # ---------------------------------------------------------- status
    def status(self, rate_hz: float, lateness_ms: float) -> Status:
        drops = getattr(self.bus, "drops", None)
        counters = {k: float(v) for k, v in self.counters().items()}
        counters["handler_errors"] = float(self.errors)
        return Status(service=self.name, t=None if math.isnan(self.last_t) else self.last_t, wall_time=time.time(), rate_hz=rate_hz,
                      lateness_ms=lateness_ms, drops=drops.total if drops is not None else 0,
                      last_error=self.last_error or (self.state_why if self.state != "ok" else ""),
                      state=self.state, counters=counters, pid=os.getpid())


class LoopStats:
    """Rate and lateness of a periodic loop over one heartbeat window."""

    def __init__(self) -> None:
        self.lateness_s: deque[float] = deque(maxlen=5000)
        self.count = 0
        self.overruns = 0
        self.t0 = time.monotonic()

    def window(self) -> tuple[float, float]:
        now = time.monotonic()
        rate = self.count / max(now - self.t0, 1e-9)
        lat = float(np.percentile(self.lateness_s, 99)) * 1e3 if self.lateness_s else 0.0
        self.count = 0
        self.lateness_s.clear()
        self.t0 = now
        return rate, lat


def run_live(node_cls: type[Node], cfg: Config, stop: threading.Event | None = None,
             bus_factory=None) -> int:
    """Run one node as this process's service until SIGINT/SIGTERM (or ``stop``)."""
    from services.common.bus import Bus

    stop = stop or threading.Event()
    # Until the session is open the default SIGTERM action applies: zenoh.open can block
    # in native code (router down), where a Python handler would never run.
    bus = (bus_factory or Bus.from_config)(cfg, node_cls.name)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    node = None
    try:
        node = node_cls(bus, cfg)
        node.setup()
        node.start_params()
        token = bus.session.liveliness().declare_token(topics.liveliness_key(bus.rig, node.name))
        queryable = bus.session.declare_queryable(
            topics.params_key(bus.rig, node.name),
            lambda q: q.reply(q.key_expr, bus_encode(node.param_state())))
        status_pub = bus.publisher(f"status/{node.name}")
        hb_period = 1.0 / cfg["runtime.heartbeat_hz"]
        stats = LoopStats()
        next_hb = time.monotonic() + hb_period
        period = 1.0 / node.tick_hz if node.tick_hz else None
        next_tick = time.monotonic()
        node.log.info("running on rig %s (pid %d)", bus.rig, os.getpid())
        while not stop.is_set():
            now = time.monotonic()
            if period is not None and now >= next_tick:
                late = now - next_tick
                n = 0
                # catch up a short backlog at full speed, skip a long one (and count it)
                while now >= next_tick and n < 20:
                    node.tick()
                    stats.count += 1
                    next_tick += period
                    n += 1
                    bus.poll(0)
                if now - next_tick > 0.05:
                    stats.overruns += int((now - next_tick) / period)
                    next_tick = now + period
                stats.lateness_s.append(late)
            if now >= next_hb:
                rate, lat = stats.window()
                if period is None:
                    rate = node.handled / hb_period
                    node.handled = 0
                st = node.status(rate, lat)
                st.counters["overruns"] = float(stats.overruns)
                st.counters["backlog"] = float(bus.backlog())
                status_pub.put(st)
                next_hb += hb_period
                if now - next_hb > hb_period:
                    next_hb = now + hb_period
            wait = min(next_hb, next_tick if period else next_hb) - time.monotonic()
            bus.poll(max(wait, 0.0) if period is None else max(min(wait, 0.002), 0.0))
        token.undeclare()
        queryable.undeclare()
        return 0
    finally:
        if node is not None:
            try:
                node.close()
            finally:
                bus.close()
        else:
            bus.close()


def bus_encode(msg) -> bytes:
    from services.common.bus import encode

    return encode(msg)
