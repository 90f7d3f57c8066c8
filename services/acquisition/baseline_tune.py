"""Tune the minimum-jerk baseline to one user, as a prosthetist would (issue 22).

The thesis' profile (knee 65° at 25 % of swing, extending at once to 2° at landing; ankle 2° at 50 %;
swing = 0.9 × the walker's swing/stance ratio × the previous stance) suits the reference walker.  A
user whose thigh comes forward less in late swing (+25° where the reference reaches +38°) and whose
hip is low at 55–75 % of swing needs the knee to stay flexed longer, or to extend later.

:func:`tune` searches the profile space on the user's own recorded strides, with the kinematic check
of :func:`services.acquisition.gait_fit.clearance` (the paper's counterfactual: the recorded thigh
angle and hip height, the plan followed perfectly, no pybullet):

* the knee's peak angle (``minjerk.knee_peak_deg``) and its time (``knee_peak_frac``);
* when the knee extends (``knee_hold_frac``: held at the peak this long first);
* the ankle's dorsiflexion peak and its time (``ankle_peak_deg``, ``ankle_peak_frac``);
* the swing duration rule (``swing_fraction`` = a multiple of the user's median swing/stance ratio).

The aim is the largest worst-stride toe/heel clearance (before the landing window), subject to

* a landing knee of 2° (``knee_final_deg``): the planned swing must end by the user's heel strike; in
  at least 90 % of the strides the planned knee is within 2° of its final angle ``LANDING_LEAD_S`` before
  the user's heel strike (the drive's lag);
* the joint ranges and velocity limits (``planner.limits.*`` and the rig's actuator limits), with a
  ``VEL_MARGIN`` share of them left for the drive's tracking.

Clearance beyond ``ENOUGH_M`` is not worth a less natural profile: scores are capped there, and among
profiles within ``TIE_M`` of the best capped score the one closest to the thesis' wins.  The search is a
coordinate ascent from the thesis' profile and from a late-extension start (100–200 evaluations,
well under a second); the result carries the worst stride's figures, so a user no profile clears is
named with the stride, the phase of swing and the missing millimetres.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

ENOUGH_M = 0.030             # clearance beyond this buys nothing at normal walking
VEL_MARGIN = 0.9             # share of the velocity limits a baseline may use (the drive's tracking needs the rest)
LANDING_TOL_DEG = 2.0        # planned knee within this of its final angle at the user's heel strike
LANDING_SHARE = 0.9          # ... in at least this share of the strides
LANDING_LEAD_S = 0.03        # ... this long before it: the drive lags the plan (a planned swing as long as the
                             # user's left the knee at 24° at landing, toe strikes on 5 of 27 swings)
TIE_M = 0.002                # profiles within this of the best score are equal; the closest to the thesis wins
GRID = {
    "swing_of_user": (0.8, 0.85, 0.9, 0.95),
    "knee_peak_deg": (55.0, 60.0, 65.0, 70.0, 75.0, 80.0),
    # not later than the thesis' 25 %: the check starts the knee at rest from the rig's push-off, which makes
    # early swing the part it models least well; a later peak (35 %) cleared young-offsets by 30 mm in the
    # check and scuffed on 8 of 9 swings in the rig, the knee flexing too slowly after toe-off
    "knee_peak_frac": (0.2, 0.225, 0.25),
    "knee_hold_frac": (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4),
    "ankle_peak_deg": (-2.0, 2.0, 5.0, 8.0, 12.0),
    "ankle_peak_frac": (0.3, 0.4, 0.5, 0.6, 0.7),
}
_SCALE = {"swing_of_user": 0.1, "knee_peak_deg": 10.0, "knee_peak_frac": 0.1, "knee_hold_frac": 0.1,
          "ankle_peak_deg": 5.0, "ankle_peak_frac": 0.2}


@dataclass(frozen=True)
class Profile:
    """A minimum-jerk profile: degrees, fractions of the planned swing; ``swing_of_user`` × the user's median
    swing/stance ratio is the swing fraction of the previous stance."""

    swing_of_user: float = 0.9
    knee_peak_deg: float = 65.0
    knee_peak_frac: float = 0.25
    knee_hold_frac: float = 0.0
    ankle_peak_deg: float = 2.0
    ankle_peak_frac: float = 0.5

    def distance(self, other: "Profile") -> float:
        """How far from ``other``, in the search's natural units (for tie-breaks)."""
        return float(sum(((getattr(self, k) - getattr(other, k)) / s) ** 2 for k, s in _SCALE.items()))

    def label(self) -> str:
        hold = f", held {100 * self.knee_hold_frac:.0f}%" if self.knee_hold_frac > 0 else ""
        return (f"knee {self.knee_peak_deg:.0f}° at {100 * self.knee_peak_frac:.0f}%{hold}, ankle "
                f"{self.ankle_peak_deg:+.0f}° at {100 * self.ankle_peak_frac:.0f}%, swing {self.swing_of_user:.2f} × "
                "the user's swing/stance")


THESIS = Profile()
LATE_START = Profile(knee_peak_deg=70.0, knee_hold_frac=0.2)


@dataclass
class Strides:
    """The user's strides on the check's sample grid (see :func:`services.acquisition.gait_fit.clearance`)."""

    s: np.ndarray            # (n, m) swing time of each sample, s
    thigh: np.ndarray        # (n, m) rad, with the fitted offset
    hip: np.ndarray          # (n, m) m, with the rig's fitting constant
    stance_s: np.ndarray     # (n,)
    user_swing_s: np.ndarray  # (n,)
    ratio: float             # median swing/stance of the user


def evaluate(p: Profile, st: Strides, model, *, min_swing_s: float, max_swing_s: float, knee0_rad: float,
             ankle0_rad: float, knee_final_deg: float = 2.0, ankle_final_deg: float = -5.0, limits=None) -> dict:
    """The profile on every stride: worst clearance and where, landing knee, whether it is within the limits."""
    from services.planning.minjerk import MinJerkParams, MinJerkPlanner

    frac = p.swing_of_user * st.ratio
    D = np.clip(frac * st.stance_s, min_swing_s, max_swing_s)
    d_ref = float(np.median(D))
    # one plan in the median swing's time: the profile is the same shape for every duration (via points at
    # rest, knots at fixed fractions), so stride i's plan at swing time s is this one at s · d_ref / D_i
    mj = MinJerkPlanner(MinJerkParams(swing_fraction=frac, min_swing_s=min_swing_s, max_swing_s=max_swing_s,
                                      knee_peak=math.radians(p.knee_peak_deg), knee_peak_frac=p.knee_peak_frac,
                                      knee_hold_frac=p.knee_hold_frac, knee_final=math.radians(knee_final_deg),
                                      ankle_peak=math.radians(p.ankle_peak_deg), ankle_peak_frac=p.ankle_peak_frac,
                                      ankle_final=math.radians(ankle_final_deg)))
    plan = mj.plan(d_ref, knee0_rad, 0.0, ankle0_rad, 0.0)
    u = st.s * (d_ref / D)[:, None]
    knee, ankle = plan.knee.eval(u.ravel()).reshape(u.shape), plan.ankle.eval(u.ravel()).reshape(u.shape)
    pts = model.planar(st.thigh, st.hip, knee, ankle)
    low = np.minimum(pts["toe"][..., 2], pts["heel"][..., 2])
    per = low.min(axis=1)
    i = int(np.argmin(per))
    j = int(np.argmin(low[i]))
    land = np.degrees(plan.knee.eval(np.minimum((st.user_swing_s - LANDING_LEAD_S) * d_ref / D, 1.5 * d_ref)))
    landing_share = float(np.mean(np.abs(land - knee_final_deg) <= LANDING_TOL_DEG))
    g = np.linspace(0.0, d_ref, 200)
    kv = float(np.max(np.abs(plan.knee.eval(g, 1)))) * d_ref / float(np.min(D))     # fastest: the shortest swing
    av = float(np.max(np.abs(plan.ankle.eval(g, 1)))) * d_ref / float(np.min(D))
    kq, aq = np.degrees(plan.knee.eval(g)), np.degrees(plan.ankle.eval(g))
    kv, av = math.degrees(kv), math.degrees(av)
    excess = 0.0             # how far outside the limits (a share of them), so an infeasible start can climb out
    if limits is not None:
        (kmin, kmax, kvmax), (amin, amax, avmax) = limits
        excess = (max(0.0, kmin - kq.min()) + max(0.0, kq.max() - kmax)) / (kmax - kmin) \
            + (max(0.0, amin - aq.min()) + max(0.0, aq.max() - amax)) / (amax - amin) \
            + max(0.0, kv / (VEL_MARGIN * kvmax) - 1.0) + max(0.0, av / (VEL_MARGIN * avmax) - 1.0)
    return {"clearance_m": float(per[i]), "stride": i, "swing_frac": float(st.s[i, j] / st.user_swing_s[i]),
            "hip_m": float(st.hip[i, j]), "thigh_deg": float(math.degrees(st.thigh[i, j])),
            "knee_deg": float(math.degrees(knee[i, j])), "p10_clearance_m": float(np.percentile(per, 10)),
            "strides_touching": int(np.sum(per < 0.0)), "strides": int(len(per)),
            "landing_knee_median_deg": float(np.median(land)), "landing_share": landing_share,
            "landing_ok": landing_share >= LANDING_SHARE, "knee_vel_max_dps": kv, "ankle_vel_max_dps": av,
            "limits_excess": excess, "within_limits": excess == 0.0,
            "swing_fraction": float(frac), "per_stride_m": per}


def _score(e: dict) -> float:
    """Capped clearance (m) when the landing and the limits hold; else below any of those, by how far off."""
    if not (e["landing_ok"] and e["within_limits"]):
        return -1.0 - e["limits_excess"] - max(0.0, LANDING_SHARE - e["landing_share"])
    return min(e["clearance_m"], ENOUGH_M)


def tune(st: Strides, model, *, start: Profile | None = None, sweeps: int = 3, **kw) -> tuple[Profile, dict, int]:
    """The best profile found, its evaluation, and how many profiles were evaluated (see the module docstring)."""
    cache: dict[Profile, dict] = {}

    def ev(p: Profile) -> dict:
        if p not in cache:
            cache[p] = evaluate(p, st, model, **kw)
        return cache[p]

    def better(a: Profile, b: Profile) -> bool:
        sa, sb = _score(ev(a)), _score(ev(b))
        if sa > sb + TIE_M:
            return True
        if sb > sa + TIE_M or sa < -1.0:
            return False
        return a.distance(THESIS) < b.distance(THESIS)

    results = []
    for p0 in ([start] if start else [THESIS, LATE_START]):
        best = p0
        for _ in range(sweeps):
            moved = False
            for k, values in GRID.items():
                for v in values:
                    cand = replace(best, **{k: v})
                    if cand != best and better(cand, best):
                        best, moved = cand, True
            if not moved:
                break
        results.append(best)
    best = results[0]
    for r in results[1:]:
        if better(r, best):
            best = r
    return best, ev(best), len(cache)


def profile_dict(p: Profile) -> dict:
    return asdict(p)
