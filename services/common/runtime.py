"""The node runtime: the one way a service runs (ARCHITECTURE.md, principle 1).

A :class:`Node` is the thin shell around one pure object.  It declares its
publishers and subscriptions in :meth:`Node.setup` and reacts to messages,
using rig time from the messages.  The same node runs

* **live** — :func:`run_live`: one OS process, a zenoh :class:`~services.common.bus.Bus`,
  a drift-free periodic loop for nodes with ``tick_hz`` (a failing ``tick()`` is counted,
  shown in the status as ``degraded`` and logged at most every 10 s; the loop goes on),
  a 2 Hz heartbeat on ``status/{service}``, a liveliness token, signed parameter updates,
  and clean shutdown on SIGINT/SIGTERM;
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
from services.common.audit import AuditLog
from services.common.auth import RequestVerifier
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
        self.errors = 0                            # handler and tick() failures
        self.tick_errors = 0
        self.last_error = ""
        self._pubs: dict[tuple[str, str | None], Any] = {}
        # this service's own key (derived from the lab secret, or its key file) and its request
        # counters in the lab's state folder, so a replay is refused after a restart too
        self.verifier = (verifier or RequestVerifier.for_service(self.name, self.rig)).bind(self.name, self.rig)
        self.audit: AuditLog | None = None        # set by start_params (live); batch mode keeps none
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
        audit_pub = self.bus.publisher(f"audit/{self.name}")
        self.audit = AuditLog(self.name, rig=self.rig, publish=audit_pub.put)
        self._params_pub = self.bus.publisher(f"params/{self.name}")
        self.subscribe(f"params/{self.name}/set", self.handle_param_set)
        self._params_pub.put(self.param_state())

    def handle_param_set(self, req: ParamSet) -> ParamAck:
        """Verify who asked, then validate and apply: a refused request changes nothing.

        Every request, accepted or refused, goes to the audit trail with the value before and
        after, the signed sender and session (the dashboard puts the account name there)."""
        reason = self.verifier.check(req)
        known = req.key in self.cfg._reg
        old = self.cfg[req.key] if known else None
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
        # a hostile value is echoed by its refusal: bounded, so a 1 MB value is not a 1 MB ack and log line
        reason = reason if len(reason) <= 300 else reason[:297] + "..."
        ack = ParamAck(request_id=req.request_id, key=req.key, ok=not reason, reason=reason,
                       value=self.cfg[req.key] if known else None)
        if reason:
            self.log.warning("refused parameter %s=%.100r: %s", req.key, req.value, reason)
        if self.audit is not None:
            self.audit.record("param_set", ok=not reason, reason=reason or "applied", key=str(req.key)[:200],
                              old=old, new=value if not reason else req.value, actor=f"{req.sender}:{req.session}"[:200],
                              request_id=str(req.request_id)[:64])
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


TICK_LOG_EVERY_S = 10.0               # a failing tick() is logged at most this often (with its traceback)


def scheduling() -> str:
    """How this process is scheduled, for its log: ``nice -10, autogroup -10, SCHED_FIFO 20``.

    ``swingsafe up`` sets it between fork and exec (``services.lab.priority``)."""
    out = [f"nice {os.getpriority(os.PRIO_PROCESS, 0):+d}"]
    try:
        with open("/proc/self/autogroup") as f:        # "/autogroup-123 nice -10"
            out.append(f"autogroup {int(f.read().split()[-1]):+d}")
    except (OSError, IndexError, ValueError):
        pass
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            out.append(f"SCHED_FIFO {os.sched_getparam(0).sched_priority}")
    except (OSError, AttributeError):
        pass
    return ", ".join(out)


class _TickGuard:
    """tick() failures: counted on the node, shown in its status, logged rate-limited; the loop goes on."""

    def __init__(self, node: Node):
        self.node = node
        self.failures = 0            # in a row
        self.last_log = -math.inf
        self.unlogged = 0

    def __call__(self) -> None:
        node = self.node
        try:
            node.tick()
        except Exception as e:  # noqa: BLE001 - a failing tick must not stop the service
            self.failed(e)
            return
        if self.failures:
            self.failures = 0
            if node.state == "degraded" and node.state_why.startswith("tick() failing"):
                node.set_state("ok", "")

    def failed(self, e: Exception) -> None:
        node = self.node
        node.errors += 1
        node.tick_errors += 1
        self.failures += 1
        node.last_error = f"tick: {type(e).__name__}: {e}"[:300]
        if self.failures == 1 or node.state != "degraded":
            # set directly: the log below is the rate-limited report, set_state would log every change
            node.state, node.state_why = "degraded", f"tick() failing: {node.last_error}"[:300]
        now = time.monotonic()
        if now - self.last_log >= TICK_LOG_EVERY_S:
            more = f" ({self.unlogged} more since the last report)" if self.unlogged else ""
            node.log.exception("tick() failed%s", more)
            self.last_log, self.unlogged = now, 0
        else:
            self.unlogged += 1


def run_live(node_cls: type[Node], cfg: Config, stop: threading.Event | None = None,
             bus_factory=None) -> int:
    """Run one node as this process's service until SIGINT/SIGTERM (or ``stop``).

    The loop sleeps only in :meth:`Bus.poll`, on the queue the zenoh threads fill, until
    the next deadline (the next tick, or the heartbeat): a message is handled as soon as it
    arrives, a tick runs on time, and an idle service does not wake to poll.  A tick never
    waits behind a long queue: dispatching stops at the tick's deadline and resumes after it.
    """
    from services.common.bus import Bus

    stop = stop or threading.Event()
    # Until the session is open the default SIGTERM action applies: zenoh.open can block
    # in native code (router down), where a Python handler would never run.
    bus = (bus_factory or Bus.from_config)(cfg, node_cls.name)
    if threading.current_thread() is threading.main_thread():
        def on_signal(*_):
            stop.set()
            bus.wake()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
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
        tick = _TickGuard(node)
        clock = time.monotonic
        poll = bus.poll
        next_hb = clock() + hb_period
        period = 1.0 / node.tick_hz if node.tick_hz else None
        next_tick = clock() if period else math.inf
        # an external ``stop`` (tests) cannot wake the queue: look at it at least this often
        max_wait = 0.25
        node.log.info("running on rig %s (pid %d, %s)", bus.rig, os.getpid(), scheduling())
        while not stop.is_set():
            now = clock()
            if now >= next_tick:
                late = now - next_tick
                n = 0
                # catch up a short backlog at full speed, skip a long one (and count it)
                while now >= next_tick and n < 20:
                    tick()
                    stats.count += 1
                    next_tick += period
                    n += 1
                    if n < 20 and now >= next_tick:
                        poll(0, max_items=16)     # a few of what arrived meanwhile (plans for the rig)
                if now - next_tick > 0.05:
                    stats.overruns += int((now - next_tick) / period)
                    next_tick = now + period
                stats.lateness_s.append(late)
            if now >= next_hb:
                try:
                    rate, lat = stats.window()
                    if period is None:
                        rate = node.handled / hb_period
                        node.handled = 0
                    st = node.status(rate, lat)
                    st.counters["overruns"] = float(stats.overruns)
                    st.counters["backlog"] = float(bus.backlog())
                    st.counters["tick_errors"] = float(node.tick_errors)
                    status_pub.put(st)
                except Exception:  # noqa: BLE001 - a broken counter must not stop the service
                    node.errors += 1
                    node.log.exception("heartbeat failed")
                next_hb += hb_period
                if now - next_hb > hb_period:
                    next_hb = now + hb_period
            wake_at = getattr(node, "wake_at", None)       # a node's own wall-clock deadline (issue 23)
            wake = wake_at() if wake_at is not None else None
            if wake is not None and clock() >= wake:
                try:
                    node.on_wake()
                except Exception:  # noqa: BLE001 - counted and logged like a handler's failure
                    node.errors += 1
                    node.log.exception("on_wake failed")
                wake = wake_at()
            deadline = min(next_hb, next_tick, wake if wake is not None else math.inf)
            wait = deadline - clock()
            if wait > 0:
                poll(min(wait, max_wait), until=deadline)
            else:
                poll(0, until=deadline)       # due already: take nothing longer than one pass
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
