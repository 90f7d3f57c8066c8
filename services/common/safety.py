"""Command safety: every joint command passes through :class:`CommandLimiter` (ARCHITECTURE.md, principle 5).

The rig applies it on every command, whatever produced the command (reactive
planner, minimum jerk, a replayed plan).  It guarantees:

* the angle lies in the joint's range of motion, and the velocity within ±limit;
* at a range limit the velocity cannot push further out (the clamped angle would
  otherwise be chased by a velocity feed-forward into the hard stop);
* optionally (when the command time is given) the angle moves no faster than the
  velocity limit between consecutive commands, so a plan switch cannot step the
  set-point;
* a NaN or inf anywhere in a command never passes: the last safe command is held
  (with zero velocity) and the rejection is counted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, NamedTuple

from services.common.config import registry


@dataclass(frozen=True)
class JointLimits:
    """One joint, radians and rad/s."""

    lo: float
    hi: float
    vel: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(f"JointLimits: need finite lo < hi, got {self.lo}, {self.hi}")
        if not (math.isfinite(self.vel) and self.vel > 0):
            raise ValueError(f"JointLimits: velocity limit must be positive, got {self.vel}")




def limits_from_config(cfg: Mapping[str, object] | None = None) -> tuple[JointLimits, JointLimits]:
    """(knee, ankle) limits from the ``planner.limits.*`` keys (degrees; the registry's defaults where
    ``cfg`` has none; see params.py for the rationale), radians out."""
    cfg = cfg or {}
    reg = registry()

    def deg(key: str) -> float:
        return math.radians(float(cfg[key] if key in cfg else reg[key].default))

    return tuple(JointLimits(deg(f"planner.limits.{j}_min_deg"), deg(f"planner.limits.{j}_max_deg"),
                             deg(f"planner.limits.{j}_vel_dps")) for j in ("knee", "ankle"))


class Command(NamedTuple):
    """A safe command, rad and rad/s."""

    knee: float
    knee_vel: float
    ankle: float
    ankle_vel: float
    clamped: bool      # some value was changed by a limit
    rejected: bool     # the input was not finite; the last safe command is held


def _clamp_joint(x: float, v: float, lim: JointLimits) -> tuple[float, float, bool]:
    xc = min(max(x, lim.lo), lim.hi)
    vc = min(max(v, -lim.vel), lim.vel)
    if xc >= lim.hi and vc > 0:
        vc = 0.0
    if xc <= lim.lo and vc < 0:
        vc = 0.0
    return xc, vc, (xc != x or vc != v)


class CommandLimiter:
    """Clamp (angle, velocity) per joint; reject non-finite commands. Deterministic, no I/O."""

    def __init__(self, knee: JointLimits | None = None, ankle: JointLimits | None = None,
                 hold: tuple[float, float] | None = None):
        dk, da = limits_from_config()
        self.knee = knee or dk
        self.ankle = ankle or da
        self.n_commands = 0
        self.n_clamped = 0
        self.n_rejected = 0
        self.reset(*(hold or (0.0, 0.0)))

    @classmethod
    def from_config(cls, cfg: Mapping[str, object]) -> "CommandLimiter":
        return cls(*limits_from_config(cfg))

    def reset(self, knee: float, ankle: float) -> None:
        """Set the command held if the very first command is rejected (e.g. the measured pose)."""
        if not (math.isfinite(knee) and math.isfinite(ankle)):
            raise ValueError(f"CommandLimiter.reset: hold pose must be finite, got {knee}, {ankle}")
        k, _, _ = _clamp_joint(knee, 0.0, self.knee)
        a, _, _ = _clamp_joint(ankle, 0.0, self.ankle)
        self.last = Command(k, 0.0, a, 0.0, False, False)
        self.last_t: float | None = None

    def apply(self, knee: float, knee_vel: float, ankle: float, ankle_vel: float,
              t: float | None = None) -> Command:
        """The safe version of a command (rad, rad/s). ``t`` (s) enables slew limiting."""
        self.n_commands += 1
        vals = (knee, knee_vel, ankle, ankle_vel)
        try:
            finite = all(math.isfinite(float(x)) for x in vals)
        except (TypeError, ValueError):
            finite = False
        if not finite or (t is not None and not math.isfinite(float(t))):
            self.n_rejected += 1
            held = self.last._replace(knee_vel=0.0, ankle_vel=0.0, clamped=False, rejected=True)
            self.last = held._replace(rejected=False)
            return held
        k, kv, ck = _clamp_joint(float(knee), float(knee_vel), self.knee)
        a, av, ca = _clamp_joint(float(ankle), float(ankle_vel), self.ankle)
        slewed = False
        if t is not None and self.last_t is not None:
            dt = float(t) - self.last_t
            if dt > 0:
                k, s1 = _slew(k, self.last.knee, self.knee.vel * dt)
                a, s2 = _slew(a, self.last.ankle, self.ankle.vel * dt)
                slewed = s1 or s2
        if t is not None:
            self.last_t = float(t)
        clamped = ck or ca or slewed
        if clamped:
            self.n_clamped += 1
        cmd = Command(k, kv, a, av, clamped, False)
        self.last = cmd
        return cmd

    def apply_deg(self, knee_deg: float, knee_vel_dps: float, ankle_deg: float, ankle_vel_dps: float,
                  t: float | None = None) -> Command:
        """Same as :meth:`apply` with degrees in and out (for shells that work in message units)."""
        c = self.apply(math.radians(knee_deg), math.radians(knee_vel_dps),
                       math.radians(ankle_deg), math.radians(ankle_vel_dps), t)
        return Command(math.degrees(c.knee), math.degrees(c.knee_vel), math.degrees(c.ankle),
                       math.degrees(c.ankle_vel), c.clamped, c.rejected)

    def counters(self) -> dict[str, float]:
        return {"commands": self.n_commands, "clamped": self.n_clamped, "rejected": self.n_rejected}


def _slew(x: float, prev: float, step: float) -> tuple[float, bool]:
    if x > prev + step:
        return prev + step, True
    if x < prev - step:
        return prev - step, True
    return x, False
