"""Scheduling priorities of the lab's processes (``lab.control_nice``, ``lab.background_nice``, ``lab.rt_priority``).

The control path (router, acquisition, estimation, prediction, planning) shares the
machine with everything else.  Each child of ``swingsafe up`` runs in a session of its own,
and with ``kernel.sched_autogroup_enabled`` (the default on most distributions) the CPU is
shared between *sessions* first: a process's own nice value only counts against the other
threads of its session, so it would weigh nothing against a busy terminal next to it.  So
the nice value is given to the process (every thread: set between fork and exec) *and* to
its session's autogroup (:func:`set_autogroup_nice`).

* control processes: ``lab.control_nice`` (default -10: about ten times the CPU share of a
  default process when both want it);
* the recorder, the dashboard and the first-start GP training: ``lab.background_nice``
  (default 0).  Not lower: zenoh's reliable topics use blocking congestion control, so a
  subscriber that falls behind (a starved recorder) holds up the router, and with it the
  control path, until its link gives way (seconds);
* ``lab.rt_priority`` > 0: the control processes are ``SCHED_FIFO`` at that priority, every
  thread (zenoh's own threads carry the samples; a real-time main thread behind them helps
  nothing).  On a shared machine this is the only thing that keeps the loop within a few
  milliseconds under heavy load, and the one thing that can take the machine from everyone
  else: the lab needs about 1.5 of 2 cores, and the kernel only keeps 5 % of each core for
  normal processes when real-time ones want it all (``kernel.sched_rt_runtime_us``).  Off by
  default; for a lab PC that runs the lab and nothing else.

Lowering a nice value and a real-time policy need ``CAP_SYS_NICE`` (root); without it the
process keeps the default priority, and its log says which it runs at.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

CONTROL = ("router", "acquisition", "estimation", "prediction", "planning")
BACKGROUND = ("recorder", "dashboard", "gp-train")


@dataclass(frozen=True)
class Priority:
    nice: int | None = None          # None: leave as inherited
    rt: int = 0                      # SCHED_FIFO priority of the whole process, 0 = off

    def describe(self) -> str:
        parts = []
        if self.nice is not None:
            parts.append(f"nice {self.nice:+d}")
        if self.rt:
            parts.append(f"SCHED_FIFO {self.rt}")
        return ", ".join(parts) or "default"


def for_service(name: str, cfg) -> Priority:
    """The priority of a lab child (``planning@sim1`` counts as ``planning``)."""
    service = name.split("@", 1)[0]
    if service in CONTROL:
        nice = int(cfg["lab.control_nice"])
        # one real-time priority for the whole path: ranking them (router > rig > planner > estimator)
        # starved the estimator behind the planner under load and was far worse
        return Priority(nice=nice if nice != 0 else None, rt=int(cfg["lab.rt_priority"]))
    if service in BACKGROUND:
        nice = int(cfg["lab.background_nice"])
        return Priority(nice=nice if nice != 0 else None)
    return Priority()


def apply(p: Priority) -> str:
    """Give the calling thread (and the threads it starts, and a program it execs) priority ``p``.

    Meant for the child between fork and exec (nothing is imported here).  Returns '' or
    what was not permitted.
    """
    why = []
    if p.nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, p.nice)
        except OSError as e:
            why.append(f"nice {p.nice:+d} not permitted ({e.strerror})")
        if os.getsid(0) == os.getpid():
            why.append(set_autogroup_nice(p.nice))
    if p.rt > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(p.rt))
        except OSError as e:
            why.append(f"SCHED_FIFO {p.rt} not permitted ({e.strerror})")
    return "; ".join(w for w in why if w)


def set_autogroup_nice(nice: int) -> str:
    """The nice value of this session's autogroup (``/proc/self/autogroup``). Returns '' or why not."""
    path = "/proc/self/autogroup"
    if not os.path.exists(path):
        return ""                   # no autogroups: the thread's nice value is what counts
    try:
        with open(path, "w") as f:
            f.write(str(nice))
    except OSError as e:
        return f"autogroup nice {nice:+d} not permitted ({e.strerror})"
    return ""
