"""Trip elicitation: the user lowers the hip on every swing (the paper's protocol).

Each swing draws one hip drop from configurable distributions:

* depth (m): normal, truncated at 0 and at ``depth_max``;
* onset (fraction of the user's swing): uniform;
* fall time (s): uniform — how fast the hip goes down;
* hold (fraction of the swing): uniform — how long it stays down;
* recovery time (s): uniform — how fast it comes back.

The drop is a sum of two quintic smoothsteps (down, then up), so hip height
stays C² and the IMU sees no impulse.  A drop that has not recovered by the
end of the swing simply continues into the landing: the user is still low
when the foot comes down, which is what produces toe strikes.

The default distributions were calibrated with
:mod:`services.acquisition.calibrate_trips` (5 seeds × 1 simulated minute) so
that the minimum-jerk baseline trips on 30–50% of elicited swings, as in the
paper (≈ 44%); the onset and hold ranges are wide enough that some drops last
into the landing, which gives toe strikes with a flexed knee as well as scuffs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.acquisition.gait_model import smoothstep
from services.common.knobs import Configurable, knob


@dataclass(frozen=True)
class ElicitationParams(Configurable):
    """Hip drops (keys ``trip.*``): depth in m, times in s or fractions of the swing, ranges as (lo, hi)."""

    depth_mean_m: float = knob("trip.depth_mean_m")
    depth_sd_m: float = knob("trip.depth_sd_m")
    depth_max_m: float = knob("trip.depth_max_m")
    onset_frac: tuple[float, float] = knob("trip.onset_frac")
    fall_s: tuple[float, float] = knob("trip.fall_s")
    hold_frac: tuple[float, float] = knob("trip.hold_frac")
    recovery_s: tuple[float, float] = knob("trip.recovery_s")


@dataclass(frozen=True)
class HipDrop:
    """One swing's drop; times in swing time (s from toe-off), depth in m."""

    depth_m: float
    onset_s: float
    fall_s: float
    hold_s: float
    recovery_s: float

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """Drop (m, positive = hip lower) at swing times ``t``."""
        t = np.asarray(t, float)
        down = smoothstep((t - self.onset_s) / self.fall_s)
        t_up = self.onset_s + self.fall_s + self.hold_s
        up = smoothstep((t - t_up) / self.recovery_s)
        return self.depth_m * (down - up)


NO_DROP = HipDrop(0.0, 0.0, 1.0, 0.0, 1.0)


class TripElicitation:
    """Draws one :class:`HipDrop` per swing from a seeded Generator."""

    def __init__(self, params: ElicitationParams | None = None, rng: np.random.Generator | None = None):
        self.p = params or ElicitationParams()
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def draw(self, swing_s: float) -> HipDrop:
        p, r = self.p, self.rng
        depth = float(np.clip(r.normal(p.depth_mean_m, p.depth_sd_m), 0.0, p.depth_max_m))
        return HipDrop(depth_m=depth,
                       onset_s=float(r.uniform(*p.onset_frac)) * swing_s,
                       fall_s=float(r.uniform(*p.fall_s)),
                       hold_s=float(r.uniform(*p.hold_frac)) * swing_s,
                       recovery_s=float(r.uniform(*p.recovery_s)))
