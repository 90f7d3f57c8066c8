"""Which command drives the prosthesis this millisecond: the received plan or a safe fallback (pure).

:class:`CommandArbiter` takes the planner's ``plan/trajectory`` messages (:meth:`on_plan`) and is
the command the rig follows (``arbiter(swing_time) -> (knee, knee rate, ankle, ankle rate)``, rad
and rad/s).  A minimum-jerk plan covers its whole swing; a reactive one must keep coming.  Until
the first plan of a swing arrives, and whenever a reactive swing's plan is older than
``acquisition.plan_stale_ms``, it drives a minimum-jerk swing of its own (the thesis baseline,
re-planned from the measured joint state) and says so (``state`` ``fallback`` with the reason,
and the ``fallbacks`` count).  A plan that does not parse or is not finite is dropped and counted
(``bad_plans``); the stale-plan rule then covers the gap.  Every command, whatever its source,
then passes the rig's command limiter.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from schemas.messages import PlanTrajectory
from services.planning.minjerk import MinJerkPlanner
from services.planning.spline import PiecewiseQuintic

PLAN_GRID_S = 0.001
R2D = 180.0 / math.pi


class Sampled:
    """A swing trajectory sampled every millisecond from its start (cheap to read at 1 kHz)."""

    def __init__(self, knee: PiecewiseQuintic, ankle: PiecewiseQuintic, t0: float, t1: float):
        self.t0 = t0
        g = np.arange(t0, max(t1, t0 + PLAN_GRID_S) + 0.2, PLAN_GRID_S)
        self.k, self.kv = knee.eval(g), knee.eval(g, 1)
        self.a, self.av = ankle.eval(g), ankle.eval(g, 1)
        self.n = len(g)

    def __call__(self, swing_time: float):
        i = min(max(int(round((swing_time - self.t0) / PLAN_GRID_S)), 0), self.n - 1)
        return float(self.k[i]), float(self.kv[i]), float(self.a[i]), float(self.av[i])


class CommandArbiter:
    def __init__(self, rig, minjerk: MinJerkPlanner, stale_s: float,
                 measured: Callable[[], tuple | None] = lambda: None):
        """``rig``: the simulator (``t``, ``swing_index``, ``phase``, ``controller``, ``last_stance_s`` and the
        true joint state, which stands in when ``measured()`` has no finite encoder reading (deg, deg/s))."""
        self.rig = rig
        self.minjerk = minjerk
        self.stale_s = stale_s
        self.measured = measured
        self.plan: Sampled | None = None
        self.plan_t = -math.inf          # rig time the current plan was made at
        self.plan_swing = -1
        self.fallback: Sampled | None = None
        self.fallback_swing = -1
        self.n_plans = self.n_fallbacks = self.n_bad_plans = 0
        self.state, self.why = "ok", ""

    def on_plan(self, msg: PlanTrajectory) -> str:
        """Take a plan for the current swing; returns why it was dropped ('' when taken or not for now)."""
        rig = self.rig
        if msg.swing != rig.swing_index or rig.phase != "swing":
            return ""
        try:
            knee = PiecewiseQuintic.from_msg(msg.knee)
            ankle = PiecewiseQuintic.from_msg(msg.ankle)
            s = Sampled(knee, ankle, float(msg.swing_time), float(knee.knots[-1]))
        except (ValueError, TypeError) as e:
            self.n_bad_plans += 1
            return f"bad plan for swing {msg.swing}: {e}"[:300]
        if not all(np.all(np.isfinite(x)) for x in (s.k, s.kv, s.a, s.av)):
            self.n_bad_plans += 1
            return f"bad plan for swing {msg.swing}: not finite"
        self.plan, self.plan_t, self.plan_swing = s, float(msg.t), msg.swing
        self.n_plans += 1
        return ""

    def __call__(self, swing_time: float):
        rig = self.rig
        have = self.plan is not None and self.plan_swing == rig.swing_index
        fresh = have and (rig.controller == "minjerk" or rig.t - self.plan_t <= self.stale_s)
        if fresh:
            self.state, self.why = "ok", ""
            return self.plan(swing_time)
        # the first plan of a swing is normally one message away: not a fallback yet
        return self._own_minjerk(swing_time, announce=not (swing_time <= self.stale_s and not have))

    def _own_minjerk(self, swing_time: float, announce: bool):
        rig = self.rig
        if self.fallback is None or self.fallback_swing != rig.swing_index or (announce and self.state != "fallback"):
            m = self.measured()
            if m is not None and all(math.isfinite(v) for v in m):
                ks, as_ = (m[0] / R2D, m[1] / R2D), (m[2] / R2D, m[3] / R2D)
            else:
                ks, as_ = (rig.knee, rig.knee_vel), (rig.ankle, rig.ankle_vel)
            D = self.minjerk.swing_duration(rig.last_stance_s)
            plan = self.minjerk.replan(swing_time, max(D, swing_time + 0.05), ks, as_)
            self.fallback = Sampled(plan.knee, plan.ankle, swing_time, plan.duration_s)
            self.fallback_swing = rig.swing_index
            if announce:
                self.n_fallbacks += 1
                age = (rig.t - self.plan_t) * 1e3 if self.plan_swing == rig.swing_index else math.inf
                self.state = "fallback"
                self.why = (f"no fresh plan for swing {rig.swing_index} "
                            f"({'none' if math.isinf(age) else f'{age:.0f} ms old'}); holding a minimum-jerk swing")
        return self.fallback(swing_time)
