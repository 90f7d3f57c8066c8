"""Supervision of the lab's processes (``swingsafe up``): start, restart with backoff, stop.

Pure-ish: no bus, no configuration.  Each child runs in its own session and process
group (so a terminal's Ctrl-C reaches only the supervisor, which then stops the
children in order), with ``PR_SET_PDEATHSIG`` (SIGKILL) so a supervisor killed outright
does not leave them behind.

* A child that exits while the supervisor runs is restarted after a backoff that
  doubles with each consecutive crash (``initial · factor^(n-1)``, capped at
  ``max``) and resets once the child has stayed up ``stable_after_s``.
* :meth:`Supervisor.stop` sends SIGTERM to every process group of the first stop
  stage (the services; the recorder finalises its file), then to the later stages
  (the router), and SIGKILLs whatever is left at the deadline; every child is reaped.
* Every start, exit and restart is an :class:`Event`, passed to ``on_event`` (``up``
  publishes them on ``status/lab``).

All methods are called from one thread (the one that created the supervisor).
"""
from __future__ import annotations

import ctypes
import functools
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from services.lab import priority as _priority     # here: nothing may be imported between fork and exec

PR_SET_PDEATHSIG = 1
try:    # resolved here, not in the child: loading a library between fork and exec can deadlock
    _LIBC = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:
    _LIBC = None


def set_pdeathsig(sig: int, parent: int | None = None) -> None:
    """Between fork and exec: the child gets ``sig`` when its parent dies (strictly: when the thread
    that forked it ends).  ``parent``: the pid that forked it; if it died before the prctl took
    effect, the child was reparented already and signals itself."""
    if _LIBC is not None:
        _LIBC.prctl(PR_SET_PDEATHSIG, int(sig))
    if parent is not None and os.getppid() != parent:
        os.kill(os.getpid(), sig)


def _child_setup(prio: _priority.Priority | None = None, parent: int | None = None) -> None:  # fork..exec
    # SIGKILL, not SIGTERM: a service blocked in zenoh.open (router gone) only sets a flag on
    # SIGTERM and would outlive a killed supervisor; recordings survive a SIGKILL (mcap recover)
    set_pdeathsig(signal.SIGKILL, parent)
    if prio is not None:
        # before exec: every thread the program starts inherits it (numpy's, zenoh's); the child is in
        # a new session (setsid ran already), so its autogroup takes the nice value too.  What is not
        # permitted is left as it was (the service's log says how it runs).
        _priority.apply(prio)


@dataclass
class ChildSpec:
    name: str
    argv: list[str]
    env: dict[str, str] | None = None      # full environment (None: inherit)
    restart: bool = True
    stop_stage: int = 0                    # lower stages stop first
    cwd: str | None = None
    deferred: bool = False                 # not started by start(); by start_child() later
    priority: _priority.Priority | None = None   # nice value / SCHED_FIFO of the whole child (None: inherited)


@dataclass
class Event:
    t: float
    name: str
    kind: str          # "start", "exit", "restart_scheduled", "gave_up", "stop"
    pid: int = 0
    returncode: int | None = None
    restarts: int = 0
    delay_s: float = 0.0

    def describe(self) -> str:
        if self.kind == "exit":
            how = (f"killed by {signal.Signals(-self.returncode).name}" if self.returncode and self.returncode < 0
                   else f"exited with code {self.returncode}")
            return f"{self.name} (pid {self.pid}) {how}"
        if self.kind == "restart_scheduled":
            return f"{self.name}: restart #{self.restarts} in {self.delay_s:.2f} s"
        if self.kind == "start":
            return f"{self.name} started (pid {self.pid})"
        return f"{self.name}: {self.kind}"


@dataclass
class _Child:
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    consecutive: int = 0
    next_start: float | None = None
    last_returncode: int | None = None
    last_exit_at: float | None = None
    log: object | None = None
    history: list[float] = field(default_factory=list)   # start times


class Supervisor:
    def __init__(self, specs: list[ChildSpec], *, backoff_initial_s: float = 0.5, backoff_max_s: float = 10.0,
                 backoff_factor: float = 2.0, stable_after_s: float = 10.0, log_dir: str | Path | None = None,
                 on_event: Callable[[Event], None] | None = None, clock: Callable[[], float] = time.monotonic):
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate child names in {names}")
        self.children = {s.name: _Child(s) for s in specs}
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.backoff_factor = backoff_factor
        self.stable_after_s = stable_after_s
        self.log_dir = Path(log_dir) if log_dir else None
        self.on_event = on_event
        self.clock = clock
        self.events: list[Event] = []
        self.stopping = False

    # ------------------------------------------------------------------ helpers
    def backoff(self, consecutive: int) -> float:
        """Delay before the restart that follows the ``consecutive``-th crash in a row (1-based)."""
        return min(self.backoff_max_s, self.backoff_initial_s * self.backoff_factor ** max(0, consecutive - 1))

    def _emit(self, ev: Event) -> None:
        self.events.append(ev)
        if len(self.events) > 1000:
            del self.events[:500]
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:  # noqa: BLE001 - a reporting failure must not stop supervision
                pass

    def _spawn(self, c: _Child, now: float) -> None:
        out = subprocess.DEVNULL
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            if c.log is None:
                c.log = open(self.log_dir / f"{c.spec.name}.log", "ab", buffering=0)
            c.log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} start {' '.join(c.spec.argv)}\n".encode())
            out = c.log
        c.proc = subprocess.Popen(c.spec.argv, env=c.spec.env, cwd=c.spec.cwd, stdin=subprocess.DEVNULL,
                                  stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                  preexec_fn=functools.partial(_child_setup, c.spec.priority, os.getpid()),
                                  close_fds=True)
        c.started_at = now
        c.next_start = None
        c.history.append(now)
        self._emit(Event(now, c.spec.name, "start", c.proc.pid, restarts=c.restarts))

    # ------------------------------------------------------------------ API
    def start(self) -> None:
        now = self.clock()
        for c in self.children.values():
            if c.proc is None and not c.spec.deferred:
                self._spawn(c, now)

    def start_child(self, name: str) -> None:
        """Start a deferred child (once); supervised like the others from then on."""
        c = self.children[name]
        if c.proc is None and not c.history and not self.stopping:
            self._spawn(c, self.clock())

    def poll(self) -> list[Event]:
        """Reap exited children, schedule and perform restarts. Returns the new events."""
        n0 = len(self.events)
        now = self.clock()
        for c in self.children.values():
            if c.proc is not None and c.proc.poll() is not None:
                rc = c.proc.returncode
                pid = c.proc.pid
                _killpg(pid, signal.SIGKILL)          # stragglers of its group
                c.proc = None
                c.last_returncode = rc
                c.last_exit_at = now
                self._emit(Event(now, c.spec.name, "exit", pid, rc, c.restarts))
                if self.stopping:
                    continue
                if not c.spec.restart:
                    self._emit(Event(now, c.spec.name, "gave_up", pid, rc, c.restarts))
                    continue
                c.consecutive = 1 if now - c.started_at >= self.stable_after_s else c.consecutive + 1
                delay = self.backoff(c.consecutive)
                c.next_start = now + delay
                c.restarts += 1
                self._emit(Event(now, c.spec.name, "restart_scheduled", pid, rc, c.restarts, delay))
            if (not self.stopping and c.proc is None and c.next_start is not None and now >= c.next_start):
                self._spawn(c, now)
        return self.events[n0:]

    def run(self, should_stop: Callable[[], bool], period_s: float = 0.05,
            tick: Callable[[], None] | None = None, max_s: float | None = None) -> None:
        """Supervise until ``should_stop()`` (or ``max_s``); ``tick`` runs every period."""
        t_end = None if max_s is None else self.clock() + max_s
        while not should_stop() and (t_end is None or self.clock() < t_end):
            self.poll()
            if tick is not None:
                tick()
            time.sleep(period_s)

    def stop(self, timeout_s: float = 3.0, stage_wait_s: float = 2.0) -> dict[str, int | None]:
        """Stop every child within ``timeout_s``; returns name → return code.

        What has not exited at ``timeout_s`` minus a margin (a fifth of it, at most 0.6 s) is
        SIGKILLed; the margin is for the kernel to run the killed processes to their end and for
        them to be reaped, which on a loaded machine is not instantaneous.
        """
        self.stopping = True
        t0 = time.monotonic()
        deadline = t0 + max(0.1, timeout_s - min(0.6, 0.2 * timeout_s))
        stages = sorted({c.spec.stop_stage for c in self.children.values()})
        for i, stage in enumerate(stages):
            group = [c for c in self.children.values() if c.spec.stop_stage == stage and c.proc is not None]
            for c in group:
                _killpg(c.proc.pid, signal.SIGTERM)
            last = i == len(stages) - 1
            stage_deadline = deadline if last else min(deadline, time.monotonic() + stage_wait_s)
            _wait_all(group, stage_deadline)
        alive = [c for c in self.children.values() if c.proc is not None and c.proc.poll() is None]
        for c in alive:
            _killpg(c.proc.pid, signal.SIGKILL)
        _wait_all(alive, max(t0 + timeout_s - 0.05, time.monotonic() + 0.05))
        codes: dict[str, int | None] = {}
        for c in self.children.values():
            if c.proc is not None:
                c.proc.poll()
                pid = c.proc.pid
                _killpg(pid, signal.SIGKILL)        # anything its group left behind
                codes[c.spec.name] = c.proc.returncode
                self._emit(Event(self.clock(), c.spec.name, "stop", pid, c.proc.returncode, c.restarts))
                c.proc = None
            else:
                codes[c.spec.name] = c.last_returncode
            if c.log is not None:
                c.log.close()
                c.log = None
        return codes

    def restart(self, name: str, timeout_s: float = 2.0) -> None:
        """A planned restart (new configuration): stop ``name`` and start it again at once.

        Not a crash: the backoff and the restart counter are untouched; the events are
        ``planned_restart`` and ``start``.
        """
        c = self.children[name]
        if c.proc is not None:
            pid = c.proc.pid
            _killpg(pid, signal.SIGTERM)
            try:
                c.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                _killpg(pid, signal.SIGKILL)
                c.proc.wait()
            _killpg(pid, signal.SIGKILL)
            self._emit(Event(self.clock(), name, "planned_restart", pid, c.proc.returncode, c.restarts))
            c.proc = None
        if not self.stopping:
            self._spawn(c, self.clock())

    def pids(self) -> dict[str, int]:
        return {n: c.proc.pid for n, c in self.children.items() if c.proc is not None and c.proc.poll() is None}

    def status(self) -> dict[str, dict]:
        now = self.clock()
        out = {}
        for n, c in self.children.items():
            alive = c.proc is not None and c.proc.poll() is None
            out[n] = {"alive": alive, "pid": c.proc.pid if alive else 0, "restarts": c.restarts,
                      "last_returncode": c.last_returncode,
                      "uptime_s": (now - c.started_at) if alive else 0.0,
                      "restart_in_s": (max(0.0, c.next_start - now) if c.next_start is not None else None)}
        return out


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _wait_all(children: list[_Child], deadline: float) -> None:
    for c in children:
        if c.proc is None:
            continue
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        try:
            c.proc.wait(remaining)
        except subprocess.TimeoutExpired:
            return


def _proc_stats():
    """(pid, stat fields after ``comm``) for every process in /proc; fields[0] is state, [1] ppid, [2] pgrp."""
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        yield int(d), stat[stat.rindex(")") + 2:].split()


def process_group_members(pgid: int) -> list[int]:
    """PIDs whose process group is ``pgid`` (from /proc; zombies included)."""
    return [pid for pid, fields in _proc_stats() if int(fields[2]) == pgid]


def cpu_seconds(pid: int) -> float | None:
    """CPU time (user + system, s) a live process has used so far (from /proc); None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from /proc)."""
    children: dict[int, list[int]] = {}
    for pid_, fields in _proc_stats():
        children.setdefault(int(fields[1]), []).append(pid_)
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            out.append(c)
            todo.append(c)
    return out
