"""Replay a recording with its original timing, and re-run stages offline on a recording (A/B).

:func:`replay` is the pacing core: it takes the clock, the sleep and the publish function, so its
schedule is testable without a bus; ``swingsafe replay`` wires it to zenoh.  :func:`rerun` feeds a
recording's inputs through the estimator / predictor / planner nodes in lockstep (``LocalBus``) and
writes a new recording with their fresh outputs, for A/B analysis of a parameter change on the same
data (open loop: the recorded sensors do not react to the new plans).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from schemas import topics
from services.common import mcap_io
from services.common.errors import UserError

# not replayed by default: live state of the services that replayed data would contradict
SKIP_PREFIXES = ("status/", "params/", "recorder/", "alive/")

# what each re-runnable service produces (its recorded outputs are replaced)
PRODUCES = {
    "estimation": ("estimate/leg", "estimate/batch"),
    "prediction": ("predict/hip",),
    "planning": ("plan/trajectory", "plan/bounds"),
}


@dataclass
class ReplayStats:
    messages: int = 0
    loops: int = 0
    lateness_s: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        if not self.lateness_s:
            return {"messages": self.messages, "loops": self.loops}
        a = np.abs(np.asarray(self.lateness_s))
        return {"messages": self.messages, "loops": self.loops, "lateness_ms_p50": float(np.percentile(a, 50) * 1e3),
                "lateness_ms_p99": float(np.percentile(a, 99) * 1e3), "lateness_ms_max": float(a.max() * 1e3)}


def replay_items(path: str | Path, *, rig: str | None = None, all_topics: bool = False) -> Iterator[tuple[int, str, bytes]]:
    """(log_time_ns, key, payload) of a recording, payloads as recorded, keys optionally moved to ``rig``."""
    for rg, name, payload, lt in mcap_io.read_messages(path, decode=False):
        if not rg:
            continue  # not a swingsafe key
        if not all_topics and name.startswith(SKIP_PREFIXES):
            continue
        yield lt, topics.key(rig or rg, name), payload


def replay(items: Callable[[], Iterable[tuple[int, str, bytes]]], publish: Callable[[str, bytes], None], *,
           speed: float = 1.0, loop: bool = False, stop: threading.Event | None = None,
           clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep,
           spin_s: float = 0.002, keep_lateness: int = 1_000_000) -> ReplayStats:
    """Publish ``items()`` so that each goes out at its log-time offset from the first, divided by ``speed``.

    Sleeps until ``spin_s`` before each deadline, then spins, so the schedule holds to well under a
    millisecond on an idle machine (``bench/bench_sessions.py`` measures it).  With ``loop`` the
    recording starts over (new time base) until ``stop`` is set.
    """
    if speed <= 0:
        raise ValueError("speed must be positive")
    st = ReplayStats()
    while True:
        t_start = None
        lt0 = None
        for lt, key, payload in items():
            if stop is not None and stop.is_set():
                return st
            if lt0 is None:
                lt0, t_start = lt, clock()
            target = t_start + (lt - lt0) / 1e9 / speed
            while True:
                now = clock()
                wait = target - now
                if wait <= 0:
                    break
                if wait > spin_s:
                    sleep(wait - spin_s)
            publish(key, payload)
            if len(st.lateness_s) < keep_lateness:
                st.lateness_s.append(clock() - target)
            st.messages += 1
        st.loops += 1
        if not loop or lt0 is None or (stop is not None and stop.is_set()):
            return st


# ---------------------------------------------------------------- offline re-run (A/B)
def rerun(paths, services: list[str], cfg, out: str | Path, *, node_classes: dict[str, type] | None = None,
          progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Run ``services`` (estimation, prediction, planning) over recordings' inputs; write ``out``.

    The new file holds every recorded message except the re-run services' outputs and statuses, plus
    the fresh outputs, logged at the log time of the input that caused them.  ``node_classes`` maps a
    service to its Node class (default: :mod:`services.common.service_cmd`).
    """
    from services.common.lockstep import LocalBus, build_nodes

    bad = [s for s in services if s not in PRODUCES]
    if bad:
        raise UserError(f"--rerun {','.join(bad)}: only {', '.join(PRODUCES)} can be re-run offline")
    if node_classes is None:
        from services.common.service_cmd import node_class

        node_classes = {s: node_class(s) for s in services}
    replaced = {t for s in services for t in PRODUCES[s]} | {f"status/{s}" for s in services}
    if isinstance(paths, (str, Path)):
        paths = [paths]
    metas = mcap_io.read_metadata(paths[0])
    rig_seen: list[str] = []
    cur_lt = [0]
    counts: dict[str, int] = {}
    with mcap_io.McapWriter(out, metadata={**metas, "rerun": {"services": ",".join(services),
                                                              "sources": ",".join(map(str, paths))}}) as w:
        def on_message(key: str, msg: Any) -> None:
            w.write(key, msg, cur_lt[0])
            counts[key] = counts.get(key, 0) + 1

        bus = None
        nodes = []
        n = 0
        # as recorded: the batches whole, as the live lab sends them
        for rg, name, msg, lt in mcap_io.read_messages(paths, samples=False):
            if bus is None:
                rig_seen.append(rg or topics.DEFAULT_RIG)
                c = cfg.copy()
                c.set("bus.rig", rig_seen[0])
                bus = LocalBus(rig_seen[0], on_message)
                nodes = build_nodes([node_classes[s] for s in services], c, bus)
            if name in replaced or not rg:
                continue
            cur_lt[0] = lt
            if rg == bus.rig and not isinstance(msg, (dict, list)):
                bus._queue.append((topics.key(rg, name), msg))   # delivered to the nodes, then written
                bus.drain()
            else:
                w.write(topics.key(rg, name), msg, lt)
            n += 1
            if progress is not None and n % 10000 == 0:
                progress(n)
        for nd in nodes:
            nd.close()
    return {"out": str(out), "inputs": n, "written": counts}
