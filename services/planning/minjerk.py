"""The minimum-jerk baseline swing controller (NOTES.md, "Minimum-jerk baseline swing").

The swing lasts a fraction (60%) of the previous stance.  The knee flexes to a
peak (65°) at 25% of swing and extends to 2° at heel strike; the ankle goes to
a 2° dorsiflexion peak at 50% and to −5° at heel strike.  ``knee_hold_frac``
(0 for the thesis) keeps the knee at its peak for that share of the swing before
it extends: when the knee extends is one of the profile's choices that
:mod:`services.acquisition.gait_fit` tunes to a user (issue 22).  Each segment is a
minimum-jerk quintic (:func:`services.planning.spline.quintic_boundary`); via
points are passed at rest (zero velocity and acceleration), which makes the
joined trajectory C² and reproduces the thesis' point-to-point segments.

The same object gives the fallback plan mid-swing (:meth:`MinJerkPlanner.replan`):
the rest of the baseline, started from the measured state so the command is
continuous — used when the pose is stale or the reactive planner cannot run.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from services.common.knobs import Configurable, knob
from services.planning.spline import PiecewiseQuintic


@dataclass(frozen=True)
class MinJerkParams(Configurable):
    """Baseline shape; angles in radians, times as fractions of the swing (keys: ``minjerk.*``)."""

    swing_fraction: float = knob("minjerk.swing_fraction")     # swing duration / previous stance duration
    default_swing_s: float = knob("minjerk.default_swing_s")   # before any stance has been measured
    min_swing_s: float = knob("minjerk.min_swing_s")
    max_swing_s: float = knob("minjerk.max_swing_s")
    knee_peak: float = knob("minjerk.knee_peak_deg", math.radians)
    knee_peak_frac: float = knob("minjerk.knee_peak_frac")
    knee_hold_frac: float = knob("minjerk.knee_hold_frac")     # at the peak this long (fraction of swing)
    knee_final: float = knob("minjerk.knee_final_deg", math.radians)
    ankle_peak: float = knob("minjerk.ankle_peak_deg", math.radians)
    ankle_peak_frac: float = knob("minjerk.ankle_peak_frac")
    ankle_final: float = knob("minjerk.ankle_final_deg", math.radians)
    # A via point closer than this is dropped: reaching it would need huge accelerations.
    min_segment_s: float = knob("minjerk.min_segment_s")


@dataclass
class SwingPlan:
    """Both joints over one swing, knots in swing time (s), radians."""

    knee: PiecewiseQuintic
    ankle: PiecewiseQuintic
    duration_s: float


def _finite(name: str, *xs: float) -> None:
    for x in xs:
        if not math.isfinite(float(x)):
            raise ValueError(f"MinJerkPlanner: {name} must be finite, got {xs}")


class MinJerkPlanner:
    """Pure, deterministic minimum-jerk swing planner (the paper's comparison controller)."""

    def __init__(self, params: MinJerkParams | None = None):
        self.p = params or MinJerkParams()

    @classmethod
    def from_config(cls, cfg: Mapping[str, object]) -> "MinJerkPlanner":
        return cls(MinJerkParams.from_config(cfg))

    def swing_duration(self, prev_stance_s: float | None) -> float:
        """60% of the previous stance, clipped to a plausible range; the default if unknown."""
        p = self.p
        if prev_stance_s is None or not math.isfinite(prev_stance_s) or prev_stance_s <= 0:
            return p.default_swing_s
        return float(np.clip(p.swing_fraction * prev_stance_s, p.min_swing_s, p.max_swing_s))

    def _joint(self, t0: float, D: float, x0: tuple[float, float, float],
               peak: float, peak_frac: float, final: float, hold_frac: float = 0.0) -> PiecewiseQuintic:
        p = self.p
        t_peak = peak_frac * D
        knots, states = [t0], [x0]
        if t_peak - t0 >= p.min_segment_s:
            knots.append(t_peak)
            states.append((peak, 0.0, 0.0))
        # held at the peak until the extension starts (a via point at rest: the hold is exact)
        t_ext = (peak_frac + max(hold_frac, 0.0)) * D
        if hold_frac > 0 and t_ext - knots[-1] >= p.min_segment_s and D - t_ext >= p.min_segment_s:
            knots.append(t_ext)
            states.append((peak, 0.0, 0.0))
        # Past (or at) the landing time: still approach the final angle over a short
        # segment instead of jumping to it.
        t_end = max(D, knots[-1] + p.min_segment_s)
        knots.append(t_end)
        states.append((final, 0.0, 0.0))
        return PiecewiseQuintic.through_states(knots, states)

    def plan(self, swing_duration_s: float, knee0_rad: float, knee_vel0: float,
             ankle0_rad: float, ankle_vel0: float) -> SwingPlan:
        """The baseline from toe-off (swing time 0), starting at the measured angles and velocities."""
        return self.replan(0.0, swing_duration_s, (knee0_rad, knee_vel0, 0.0), (ankle0_rad, ankle_vel0, 0.0))

    def replan(self, swing_time_s: float, swing_duration_s: float,
               knee_state: tuple[float, ...], ankle_state: tuple[float, ...]) -> SwingPlan:
        """The rest of the baseline from ``swing_time_s``, started at the measured joint states.

        ``*_state`` is (θ, θ̇) or (θ, θ̇, θ̈) in rad, rad/s, rad/s².  Via points
        already passed (or closer than ``min_segment_s``) are skipped, so the
        plan goes straight to the landing angle late in swing.
        """
        _finite("swing time/duration", swing_time_s, swing_duration_s)
        if swing_duration_s <= 0:
            raise ValueError(f"MinJerkPlanner: swing duration must be positive, got {swing_duration_s}")
        if swing_time_s < 0:
            raise ValueError(f"MinJerkPlanner: swing time must be ≥ 0, got {swing_time_s}")
        ks = tuple(knee_state) + (0.0,) * (3 - len(knee_state))
        as_ = tuple(ankle_state) + (0.0,) * (3 - len(ankle_state))
        _finite("knee state", *ks)
        _finite("ankle state", *as_)
        p = self.p
        knee = self._joint(swing_time_s, swing_duration_s, ks[:3], p.knee_peak, p.knee_peak_frac, p.knee_final,
                           p.knee_hold_frac)
        ankle = self._joint(swing_time_s, swing_duration_s, as_[:3], p.ankle_peak, p.ankle_peak_frac, p.ankle_final)
        return SwingPlan(knee=knee, ankle=ankle, duration_s=float(swing_duration_s))
