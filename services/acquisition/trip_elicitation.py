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
from typing import Mapping

import numpy as np

from services.acquisition.gait_model import cfg_get, smoothstep


@dataclass(frozen=True)
class ElicitationParams:
    depth_mean_m: float = 0.030
    depth_sd_m: float = 0.010
    depth_max_m: float = 0.08
    onset_frac: tuple[float, float] = (0.10, 0.45)
    fall_s: tuple[float, float] = (0.06, 0.12)
    hold_frac: tuple[float, float] = (0.15, 0.60)
    recovery_s: tuple[float, float] = (0.08, 0.20)

    @classmethod
    def from_config(cls, cfg: Mapping[str, object]) -> "ElicitationParams":
        d = cls()
        g = lambda k, v: cfg_get(cfg, k, v)  # noqa: E731
        return cls(depth_mean_m=float(g("trip.depth_mean_m", d.depth_mean_m)),
                   depth_sd_m=float(g("trip.depth_sd_m", d.depth_sd_m)),
                   depth_max_m=float(g("trip.depth_max_m", d.depth_max_m)),
                   onset_frac=tuple(g("trip.onset_frac", list(d.onset_frac))),
                   fall_s=tuple(g("trip.fall_s", list(d.fall_s))),
                   hold_frac=tuple(g("trip.hold_frac", list(d.hold_frac))),
                   recovery_s=tuple(g("trip.recovery_s", list(d.recovery_s))))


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
