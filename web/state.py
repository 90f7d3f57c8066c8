"""What the dashboard knows about one rig, built from messages only (no I/O, no clock of its own).

The live dashboard feeds it from the bus; the replay scrubber feeds a fresh one from an MCAP
file up to the slider time.  Both draw the same :class:`LabView`, so what a recording shows is
what the lab showed.

Swings start at ``gait/events`` ``toe_off`` and end at ``heel_strike``/``toe_strike``; until
a gait event has been seen, the estimator's ``phase`` is used instead.
"""
from __future__ import annotations

import math
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.messages import (EstimateLeg, GaitEvent, PlanBounds, PlanTrajectory, PredictHip, Status,
                              TruthLeg, TruthTrip)

# columns of a pose history row
H_T, H_HEEL, H_TOE, H_KNEE, H_ANKLE, H_THIGH, H_HIPH = 0, slice(1, 4), slice(4, 7), 7, 8, 9, 10
ROW = 11
ANCHORED_TOE_M = 0.15    # an estimated stance toe this close to the origin: the estimator has anchored on it


@dataclass
class Swing:
    index: int
    t0: float
    controller: str = "none"
    t_end: float | None = None
    rows: list = field(default_factory=list)      # pose history rows (see H_*), rig time order
    from_phase: bool = False                      # begun by the estimator's phase, before any gait event

    def array(self) -> np.ndarray:
        return np.asarray(self.rows, dtype=float).reshape(-1, ROW)


@dataclass
class ServiceHealth:
    status: Status | None = None
    received_at: float = -math.inf      # receiver wall time of the last heartbeat
    alive: bool | None = None          # liveliness token (None: never seen either way)
    changed_at: float = -math.inf


class LabView:
    """State of one rig as the dashboard shows it."""

    def __init__(self, rig: str = "sim0", max_trips: int = 50, max_rows: int = 2000):
        self.rig = rig
        self.max_rows = max_rows
        self.estimate: EstimateLeg | None = None
        self.estimate_wall: float = math.nan     # receive wall time of the newest estimate
        self.truth: TruthLeg | None = None
        self.truth_anchor = np.zeros(2)          # truth toe xy of the last stance (step-frame origin)
        self.phase = "stance"
        self.events_seen = False
        self.current: Swing | None = None
        self.last: Swing | None = None
        self.swing_count = 0
        self.swings_by_controller: dict[str, int] = defaultdict(int)
        self.trips: deque = deque(maxlen=max_trips)   # (TruthTrip, position in the step frame)
        self.trips_by_controller: dict[str, int] = defaultdict(int)
        self.predict: PredictHip | None = None
        self.trajectory: PlanTrajectory | None = None
        self.bounds: PlanBounds | None = None
        self.solve_ms: deque = deque(maxlen=200)
        self.plan_status: dict[str, int] = defaultdict(int)
        self.services: dict[str, ServiceHealth] = defaultdict(ServiceHealth)
        self.version = 0            # bumps on anything the scene shows
        self.panel_version = 0      # bumps on anything the panels show

    # ------------------------------------------------------------------ swings
    def _start_swing(self, t: float, index: int | None, controller: str) -> None:
        if self.current is not None and self.current.t0 == t:
            return
        old = self.current
        if old is not None and old.t_end is None:
            old.t_end = t
        new = Swing(index=self.swing_count if index is None else index, t0=t, controller=controller)
        if old is not None:
            # estimates that arrived before the event but belong to the new swing move over
            keep = [r for r in old.rows if r[H_T] < t]
            new.rows = [r for r in old.rows if r[H_T] >= t]
            old.rows = keep
            self.last = old
        self.current = new
        self.phase = "swing"
        self.swing_count += 1
        self.swings_by_controller[controller] += 1
        self.panel_version += 1

    def _end_swing(self, t: float) -> None:
        if self.current is not None and self.current.t_end is None:
            self.current.t_end = t
            self.current.rows = [r for r in self.current.rows if r[H_T] <= t]
        self.phase = "stance"
        self.panel_version += 1

    def _relabel(self, sw: Swing, index: int, controller: str) -> None:
        """A swing begun from the estimator's phase learns its index and controller from the bus."""
        self.swings_by_controller[sw.controller] -= 1
        if self.swings_by_controller[sw.controller] <= 0:
            del self.swings_by_controller[sw.controller]
        sw.index, sw.controller, sw.from_phase = index, controller, False
        self.swings_by_controller[controller] += 1
        self.panel_version += 1

    def on_event(self, ev: GaitEvent) -> None:
        first = not self.events_seen
        self.events_seen = True
        cur = self.current
        # the page opened mid-walk and the estimator's phase began this swing: the first event is
        # about it (not a second swing, nor one of controller "none")
        adopt = first and cur is not None and cur.from_phase and (
            (ev.kind == "toe_off" and cur.t_end is None and abs(cur.t0 - ev.t) < 0.3)
            or (ev.kind in ("heel_strike", "toe_strike") and ev.t >= cur.t0))
        if adopt:
            self._relabel(cur, ev.swing, ev.controller)
        if ev.kind == "toe_off" and not adopt:
            self._start_swing(ev.t, ev.swing, ev.controller)
        elif ev.kind in ("heel_strike", "toe_strike"):
            self._end_swing(ev.t)
        self.version += 1

    # ------------------------------------------------------------------ poses
    def on_estimate(self, m: EstimateLeg, wall: float = math.nan, keep: bool = True) -> None:
        """The newest pose (always drawn); ``keep`` adds it to the swing's traces and angle history."""
        self.estimate = m
        self.estimate_wall = wall
        self.version += 1
        if not self.events_seen:
            if m.phase == "swing" and self.phase != "swing":
                self._start_swing(m.t, None, self.truth.controller if self.truth else "none")
                self.current.from_phase = True
            elif m.phase == "stance" and self.phase == "swing":
                self._end_swing(m.t)
        sw = self.current
        if keep and sw is not None and m.t >= sw.t0 and (sw.t_end is None or m.t <= sw.t_end):
            if not sw.rows or m.t > sw.rows[-1][H_T]:
                sw.rows.append([m.t, *m.heel, *m.toe, m.knee_deg, m.ankle_deg, m.thigh_angle_deg, m.hip_height_m])
                if len(sw.rows) > self.max_rows:
                    del sw.rows[: len(sw.rows) - self.max_rows]
                self.panel_version += 1

    def on_truth(self, m: TruthLeg) -> None:
        self.truth = m
        cur = self.current
        if cur is not None and cur.from_phase and cur.controller == "none" and m.phase == "swing":
            self._relabel(cur, m.swing, m.controller)
        if m.phase == "stance" and self._estimate_anchored():
            self.truth_anchor = np.asarray(m.toe[:2], float)
        self.version += 1

    def _estimate_anchored(self) -> bool:
        """Has the estimator re-anchored its step frame on this stance?  It does so some time into the
        stance (``ekf.toe_delay_s`` after its load-on), after which its stance toe sits at the origin;
        before that it still draws in the previous step's frame, and so must the truth ghost, or the
        ghost jumps a step ahead of the estimate at every heel strike.  Without estimates (a truth-only
        replay) the truth's stance toe anchors at once."""
        e = self.estimate
        if e is None:
            return True
        return e.phase == "stance" and math.hypot(e.toe[0], e.toe[1]) < ANCHORED_TOE_M

    def truth_in_step_frame(self, p) -> np.ndarray:
        """A truth (world-frame) point in the step frame of the last stance: toe of that stance at x=y=0."""
        q = np.array(p, dtype=float)
        q[..., :2] -= self.truth_anchor
        return q

    def on_trip(self, m: TruthTrip) -> None:
        self.trips.append((m, self.truth_in_step_frame(m.position)))
        self.trips_by_controller[m.controller] += 1
        self.version += 1

    # ------------------------------------------------------------------ forecasts and plans
    def on_predict(self, m: PredictHip) -> None:
        self.predict = m
        self.panel_version += 1

    def on_trajectory(self, m: PlanTrajectory) -> None:
        self.trajectory = m
        self.solve_ms.append(m.solve_ms)
        self.plan_status[m.status] += 1
        self.panel_version += 1

    def on_bounds(self, m: PlanBounds) -> None:
        self.bounds = m
        self.panel_version += 1

    # ------------------------------------------------------------------ health
    def on_status(self, m: Status, wall: float) -> None:
        h = self.services[m.service]
        h.status = m
        h.received_at = wall
        if h.alive is None:
            h.alive = True

    def on_alive(self, service: str, alive: bool, wall: float) -> None:
        h = self.services[service]
        h.alive = alive
        h.changed_at = wall

    def health(self, now: float, stale_after_s: float) -> dict[str, dict[str, Any]]:
        """Per service: ok (alive and a fresh heartbeat in state ok/degraded), age, rate, lateness, why."""
        out = {}
        for name, h in sorted(self.services.items()):
            age = now - h.received_at
            st = h.status
            why = ""
            if h.alive is False:
                why = "dead (liveliness token gone)"
            elif st is None:
                why = "no heartbeat yet"
            elif age > stale_after_s:
                why = f"stale (last heartbeat {age:.1f} s ago)"
            elif st.state == "error":
                why = st.last_error or "error"
            level = "dead" if why else ("warn" if st is not None and st.state != "ok" else "ok")
            out[name] = {
                "level": level, "why": why or (st.last_error if st is not None and st.state != "ok" else ""),
                "age_s": age, "state": st.state if st else "?",
                "rate_hz": st.rate_hz if st else math.nan, "lateness_ms": st.lateness_ms if st else math.nan,
                "drops": st.drops if st else 0, "counters": st.counters if st else {},
            }
        return out

    # ------------------------------------------------------------------ summaries
    def trip_table(self) -> list[tuple[str, int, int, float]]:
        """(controller, swings, trips, trip rate) for every controller seen."""
        ctrls = sorted(set(self.swings_by_controller) | set(self.trips_by_controller))
        rows = []
        for c in ctrls:
            n = self.swings_by_controller.get(c, 0)
            k = self.trips_by_controller.get(c, 0)
            rows.append((c, n, k, k / n if n else math.nan))
        return rows

    def planner_stats(self) -> dict[str, Any]:
        ms = np.asarray(self.solve_ms, float)
        tr = self.trajectory
        return {
            "solve_ms_p50": float(np.median(ms)) if ms.size else math.nan,
            "solve_ms_max": float(ms.max()) if ms.size else math.nan,
            "status": tr.status if tr else "-",
            "qp_failures": tr.qp_failures if tr else 0,
            "fallbacks": tr.fallbacks if tr else 0,
            "mode": tr.mode if tr else "",
            "controller": tr.controller if tr else "-",
        }
