"""Gait phase from the load cell (pure): the leg's own stance/swing and its gait events.

The simulated rig knows its phase; a real leg reads it from the pylon load cell.  Stance while
the force on the foot ``|F|`` exceeds ``osl.stance_on_n``, swing once it falls below
``osl.stance_off_n`` (hysteresis), each change held for ``osl.phase_debounce_ms`` so that a
spike is not a step.  Events, as the rig's (``schemas/messages.GaitEvent``): ``toe_off`` (a swing
starts; its controller drawn in the stance before, as the rig's A/B), ``heel_strike`` (the swing
ends; a load cell cannot tell heel from toe without the centre of pressure, so every landing is a
heel strike here), and ``stance_anchor`` ``osl.anchor_ms`` after it (the foot flat: the
estimator's anchor, as the rig's ``rig.loading_s``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.knobs import Configurable, knob


@dataclass(frozen=True)
class PhaseParams(Configurable):
    on_n: float = knob("osl.stance_on_n")
    off_n: float = knob("osl.stance_off_n")
    debounce_ms: float = knob("osl.phase_debounce_ms")
    anchor_ms: float = knob("osl.anchor_ms")
    controller: str = knob("rig.controller")


@dataclass
class PhaseEvent:
    t: float
    kind: str
    swing: int
    controller: str


class PhaseDetector:
    """Feed each tick's force; read ``phase``, ``swing_index``, ``controller``, ``last_stance_s``."""

    def __init__(self, p: PhaseParams, seed: int = 0):
        if not p.off_n < p.on_n:
            raise ValueError(f"osl.stance_off_n ({p.off_n}) must be below osl.stance_on_n ({p.on_n})")
        self.p = p
        self.rng = np.random.default_rng([seed, 24])
        self.phase = "stance"
        self.swing_index = 0
        self.controller = self._draw()
        self.next_controller = self.controller
        self.last_stance_s: float | None = None
        self.stance_t0 = 0.0
        self.swing_t0 = 0.0
        self._pending_since: float | None = None
        self._anchor_due: float | None = None
        self.armed = False        # no toe_off before the leg has once been loaded (a start in the air)

    def _draw(self) -> str:
        if self.p.controller == "ab":
            return "minjerk" if self.rng.random() < 0.5 else "reactive"
        return self.p.controller

    def swing_time(self, t: float) -> float:
        return t - self.swing_t0 if self.phase == "swing" else 0.0

    def step(self, t: float, force_n) -> list[PhaseEvent]:
        f = math.sqrt(sum(float(x) * float(x) for x in force_n))
        out: list[PhaseEvent] = []
        if self._anchor_due is not None and t >= self._anchor_due - 1e-9:
            self._anchor_due = None
            out.append(PhaseEvent(t, "stance_anchor", self.swing_index, self.controller))
            self.next_controller = self._draw()           # drawn in stance, unseen by the user
        if f > self.p.on_n:
            self.armed = True
        want_change = (f < self.p.off_n and self.armed) if self.phase == "stance" else (f > self.p.on_n)
        if not math.isfinite(f):
            want_change = False                           # a NaN force changes nothing
        if not want_change:
            self._pending_since = None
            return out
        if self._pending_since is None:
            self._pending_since = t
        if (t - self._pending_since) * 1e3 + 1e-9 < self.p.debounce_ms:
            return out
        # the event is this tick's (the planner times the swing from the toe_off it receives)
        self._pending_since = None
        t0 = t
        if self.phase == "stance":
            self.last_stance_s = t0 - self.stance_t0
            self.phase, self.swing_t0 = "swing", t0
            self.swing_index += 1
            self.controller = self.next_controller
            out.append(PhaseEvent(t, "toe_off", self.swing_index, self.controller))
        else:
            self.phase, self.stance_t0 = "stance", t0
            out.append(PhaseEvent(t, "heel_strike", self.swing_index, self.controller))
            self._anchor_due = t0 + self.p.anchor_ms / 1e3
        return out
