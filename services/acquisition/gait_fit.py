"""Fit the rig to a user from their gait CSV (issue 14), and say whether the baseline can walk it.

A person's prosthesis is built for their body and the baseline is tuned to their gait.  From a
user-gait CSV (:func:`services.acquisition.user_gait_csv.load_user_gait_csv`) :func:`fit` derives:

* **thigh-angle offset** (``gait.thigh_offset_deg``): IMU recordings carry a mounting offset in the
  global thigh angle (the reference data's README: "the angle offsets differ per recording").  The
  offset is the difference between the file's stride-mean thigh angle and the reference walker's
  (``default_gait.json``: 7.0°, matched to OpenSim's subject01).  Left in, an offset of −12° makes the
  user carry the thigh 12° more extended through swing than a person does, and the baseline's toe
  catches the ground at mid-swing on every step (measured: 17 of 18 swings, landing knee ≈ 55°; with
  the offset fitted, 0 of 18).
* **leg lengths** (``leg.thigh_length_m``, ``leg.shank_length_m``): the stance hip height at
  single-support mid-stance over the flat-footed leg with ``rig.midstance_knee_deg`` of flexion at the
  (corrected) thigh angle; both segments scale together, within ±15 %, when the difference exceeds 5 %.  The rig's one-constant fitting
  (``RigSimulator.hip_fit_offset_m``) takes up what remains.
* **swing timing** (``minjerk.swing_fraction``, ``min_swing_s``, ``max_swing_s``, ``default_swing_s``):
  the thesis' rule is "swing = 60 % of the previous stance", i.e. 0.9 × the reference walker's own
  swing/stance ratio (0.667); 0.9 × the median of *this user's* ratios is used (a 55 % stance makes it
  0.74, and with 0.6 the knee was extended 0.13 s before the user's swing ended: scuffs on 18 of 18), and the planned
  swing is kept within the user's own swing range (so a trip, which lengthens the rig's stance, cannot
  lengthen the next planned swing beyond what the user does).
* **minimum-jerk targets** the thesis states as the able-bodied reference (knee 65° at 25 % of swing,
  2° at landing; ankle 2° at 50 %, −5° at landing): their timing is scaled with the user's swing by the
  fitted duration; the knee peak is raised (in 1° steps, up to 75°) only when the kinematic check
  below finds the toe closer than ``CLEARANCE_M`` to the ground with 65°.

:func:`check` replays the user's recorded thigh angle and hip height through the leg model with the
fitted baseline followed perfectly (the paper's counterfactual), stride by stride, over the swing
before the landing window, and names what makes a gait unwalkable ("hip drops to 0.84 m at mid-swing;
the leg needs 0.88 m").  :func:`apply_fit` writes the fitted values into a configuration where the
user left the defaults, and returns what it did, for printing.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from services.acquisition.gait_model import DEFAULT_GAIT_PATH

CLEARANCE_M = 0.010          # the toe/heel should stay this far above the ground before the landing window
KNEE_PEAK_MAX_DEG = 75.0
LANDING_WINDOW_FRAC = 0.75
LEG_SCALE_TOL = 0.05
# The plan starts at rest from this toe-off pose: the rig's push-off gives 29–41° of knee at 30–130 °/s and −10°
# of ankle (measured on the default, young-offsets and late-low-mid users); at rest from the low end is the
# conservative case (the knee has the furthest to go, from standstill).
TOE_OFF_KNEE_DEG = 40.0
TOE_OFF_ANKLE_DEG = -10.0
SWING_OF_USER = 0.9          # planned swing / the user's swing (thesis: 0.6 × stance = 0.9 × 0.667 × stance)


def reference_thigh_mean_deg() -> float:
    """Stride-mean thigh angle of the reference walker (the calibrated default user)."""
    return float(json.loads(Path(DEFAULT_GAIT_PATH).read_text())["thigh_angle_deg"][0])


@dataclass
class StrideTable:
    start: np.ndarray       # sample index of heel strike
    toe_off: np.ndarray
    end: np.ndarray
    stance_s: np.ndarray
    swing_s: np.ndarray


def strides(data: dict[str, np.ndarray]) -> StrideTable:
    from services.acquisition.user_gait_csv import _cuts

    cuts = _cuts(data, "gait")
    t = data["time_s"]
    a = np.array([c[0] for c in cuts])
    o = np.array([c[1] for c in cuts])
    b = np.array([c[2] for c in cuts])
    return StrideTable(a, o, b, t[o] - t[a], t[b] - t[o])


@dataclass
class Fit:
    thigh_offset_deg: float
    leg_scale: float
    thigh_length_m: float
    shank_length_m: float
    swing_fraction: float
    min_swing_s: float
    max_swing_s: float
    default_swing_s: float
    knee_peak_deg: float
    strides: int
    stride_s: float
    stance_s: float
    swing_s: float
    stance_frac: float
    thigh_range_deg: tuple[float, float]
    hip_excursion_m: float
    clearance: dict = field(default_factory=dict)     # the kinematic check with the fit
    clearance_unfitted: dict = field(default_factory=dict)   # and with the defaults
    # the profile (issue 22): tuned by baseline_tune, or the thesis' shape with the issue-14 knee peak
    knee_peak_frac: float = 0.25
    knee_hold_frac: float = 0.0
    ankle_peak_deg: float = 2.0
    ankle_peak_frac: float = 0.5
    tuned: bool = False
    profiles_evaluated: int = 0
    clearance_untuned: dict = field(default_factory=dict)    # the fit's offset, legs and timing, the thesis' shape

    def config(self) -> dict:
        """The configuration keys this fit sets."""
        return {"gait.thigh_offset_deg": round(self.thigh_offset_deg, 2),
                "leg.thigh_length_m": round(self.thigh_length_m, 4), "leg.shank_length_m": round(self.shank_length_m, 4),
                "minjerk.swing_fraction": round(self.swing_fraction, 3), "minjerk.min_swing_s": round(self.min_swing_s, 3),
                "minjerk.max_swing_s": round(self.max_swing_s, 3), "minjerk.default_swing_s": round(self.default_swing_s, 3),
                "minjerk.knee_peak_deg": round(self.knee_peak_deg, 1),
                "minjerk.knee_peak_frac": round(self.knee_peak_frac, 3), "minjerk.knee_hold_frac": round(self.knee_hold_frac, 3),
                "minjerk.ankle_peak_deg": round(self.ankle_peak_deg, 1),
                "minjerk.ankle_peak_frac": round(self.ankle_peak_frac, 3)}

    def profile_label(self) -> str:
        hold = f", held {100 * self.knee_hold_frac:.0f}% of swing" if self.knee_hold_frac > 0 else ""
        return (f"knee {self.knee_peak_deg:.0f}° at {100 * self.knee_peak_frac:.0f}%{hold}, ankle "
                f"{self.ankle_peak_deg:+.0f}° at {100 * self.ankle_peak_frac:.0f}%")

    def summary(self) -> str:
        return (f"thigh offset {self.thigh_offset_deg:+.1f}°, leg {self.thigh_length_m:.3f}/{self.shank_length_m:.3f} m "
                f"(×{self.leg_scale:.3f}), swing {self.swing_fraction:.2f} × stance "
                f"({self.min_swing_s:.2f}–{self.max_swing_s:.2f} s), "
                + (f"tuned profile: {self.profile_label()}" if self.tuned else f"knee peak {self.knee_peak_deg:.0f}°"))


def _leg(cfg=None, scale: float = 1.0):
    from services.common.leg_model import LegModel, LegParams

    lp = LegParams.from_config(cfg) if cfg is not None else LegParams()
    if scale != 1.0:
        lp = lp.replace(thigh_length_m=lp.thigh_length_m * scale, shank_length_m=lp.shank_length_m * scale)
    return LegModel(lp), lp


def _single_support(st: StrideTable, i: int) -> slice:
    """Mid-stance on the prosthesis side: 30–70 % of stance (the other foot is off the ground)."""
    a, o = int(st.start[i]), int(st.toe_off[i])
    n = o - a
    return slice(a + int(0.3 * n), a + int(0.7 * n) + 1)


def _fit_offset(model, th: np.ndarray, hip: np.ndarray, st: StrideTable, knee_ms: float) -> float:
    """The rig's hip fitting constant, as RigSimulator._fit_offset does (first stride, thigh nearest 0)."""
    a, o = int(st.start[0]), int(st.toe_off[0])
    i = a + int(np.argmin(np.abs(th[a:o])))
    rel = model.planar(th[i], 0.0, knee_ms, knee_ms - th[i])
    return -float(rel["heel"][2]) - float(hip[i])


def stride_set(data: dict[str, np.ndarray], *, thigh_offset_deg: float = 0.0, leg_scale: float = 1.0,
               midstance_knee_deg: float = 5.0, cfg=None, samples: int = 60):
    """The user's strides on the kinematic check's grid (:class:`services.acquisition.baseline_tune.Strides`)
    and the leg model: per stride, from 60 ms after toe-off (the rig's first clearing) to the landing window,
    the recorded thigh angle (with the offset) and hip height (with the rig's fitting constant)."""
    from services.acquisition.baseline_tune import Strides

    th = np.radians(np.asarray(data["thigh_angle_deg"], float) + thigh_offset_deg)
    hip = np.asarray(data["hip_height_m"], float)
    t = np.asarray(data["time_s"], float)
    st = strides(data)
    model, _ = _leg(cfg, leg_scale)
    off = _fit_offset(model, th, hip, st, math.radians(midstance_knee_deg))
    user_sw = st.swing_s
    s = np.array([np.linspace(0.06, max(LANDING_WINDOW_FRAC * w, 0.07), samples) for w in user_sw])
    tt = t[st.toe_off][:, None] + s
    return Strides(s=s, thigh=np.interp(tt, t, th), hip=np.interp(tt, t, hip) + off, stance_s=st.stance_s,
                   user_swing_s=user_sw, ratio=float(np.median(st.swing_s / st.stance_s))), model


def _limits(cfg):
    """((knee min, max °, vel °/s), (ankle ...)): the command limits, the velocity the lower of the planner's
    and the rig actuator's."""
    from services.common.config import Config

    c = cfg if cfg is not None and "planner.limits.knee_min_deg" in cfg else Config({})
    kv = min(float(c["planner.limits.knee_vel_dps"]), math.degrees(float(c["rig.knee_vel_rad_s"])))
    av = min(float(c["planner.limits.ankle_vel_dps"]), math.degrees(float(c["rig.ankle_vel_rad_s"])))
    return ((float(c["planner.limits.knee_min_deg"]), float(c["planner.limits.knee_max_deg"]), kv),
            (float(c["planner.limits.ankle_min_deg"]), float(c["planner.limits.ankle_max_deg"]), av))


def _check_dict(e: dict, ss, min_swing_s: float, max_swing_s: float) -> dict:
    """An evaluation in the check's terms (what the hip would need, the planned and user swing of the worst)."""
    i = e["stride"]
    D = float(np.clip(e["swing_fraction"] * ss.stance_s[i], min_swing_s, max_swing_s))
    return {**e, "needs_hip_m": e["hip_m"] - e["clearance_m"] + CLEARANCE_M, "planned_swing_s": D,
            "user_swing_s": float(ss.user_swing_s[i]), "strides_below": int(e.get("strides_below", 0))}


def clearance(data: dict[str, np.ndarray], *, thigh_offset_deg: float = 0.0, leg_scale: float = 1.0,
              swing_fraction: float = 0.6, min_swing_s: float = 0.2, max_swing_s: float = 0.8,
              knee_peak_deg: float = 65.0, midstance_knee_deg: float = 5.0, cfg=None, profile=None) -> dict:
    """The baseline, followed perfectly, over the user's recorded strides: toe/heel clearance in swing.

    Per stride: the thigh angle (with the offset) and the hip height (with the rig's fitting constant)
    as recorded; the knee and ankle of the minimum-jerk plan from the toe-off pose ``TOE_OFF_KNEE_DEG``,
    ``TOE_OFF_ANKLE_DEG`` at rest (the rig's push-off, its less flexed end: the conservative case); the lowest of
    toe and heel over the swing until the landing window.  ``profile`` (a
    :class:`~services.acquisition.baseline_tune.Profile`) gives the whole shape; without it the thesis'
    shape with ``knee_peak_deg`` and ``swing_fraction``.  Returns the worst stride's figures.
    """
    from services.acquisition import baseline_tune as bt

    ss, model = stride_set(data, thigh_offset_deg=thigh_offset_deg, leg_scale=leg_scale,
                           midstance_knee_deg=midstance_knee_deg, cfg=cfg)
    p = profile or bt.Profile(swing_of_user=swing_fraction / ss.ratio, knee_peak_deg=knee_peak_deg)
    e = bt.evaluate(p, ss, model, min_swing_s=min_swing_s, max_swing_s=max_swing_s, knee0_rad=math.radians(TOE_OFF_KNEE_DEG),
                    ankle0_rad=math.radians(TOE_OFF_ANKLE_DEG), limits=_limits(cfg))
    per = e.pop("per_stride_m")
    out = _check_dict(e, ss, min_swing_s, max_swing_s)
    out["strides_below"] = int(np.sum(per < CLEARANCE_M))
    return out


def fit(data: dict[str, np.ndarray], cfg=None) -> Fit:
    """Everything the rig and the baseline take from this user's gait (see the module docstring)."""
    knee_ms = float(cfg["rig.midstance_knee_deg"]) if cfg is not None and "rig.midstance_knee_deg" in cfg else 5.0
    st = strides(data)
    thigh = np.asarray(data["thigh_angle_deg"], float)
    hip = np.asarray(data["hip_height_m"], float)
    t = np.asarray(data["time_s"], float)
    whole = np.concatenate([np.arange(a, b) for a, b in zip(st.start, st.end)])
    offset = reference_thigh_mean_deg() - float(np.mean(thigh[whole]))
    th_rad = np.radians(thigh + offset)
    # leg length: single-support stance hip over the flat-footed, slightly flexed leg
    model, lp = _leg(cfg)
    k = math.radians(knee_ms)
    ss = np.concatenate([np.arange(len(t))[_single_support(st, i)] for i in range(len(st.start))])
    reach = -model.planar(th_rad[ss], 0.0, k, k - th_rad[ss])["heel"][:, 2]
    scale = float(np.median((hip[ss] - lp.ankle_height_m) / (reach - lp.ankle_height_m)))
    # Only a clearly different body (> 5 %): a few per cent are within what the recording's angle offsets put
    # into a derived hip height, and the rig's one-constant fitting takes those up.  (Scaling by 0.976 for
    # young-offsets lowered the fitted hip by 9 mm and the toe scuffed right after toe-off on 5 of 18 swings.)
    scale = float(np.clip(scale, 0.85, 1.15)) if abs(scale - 1.0) > LEG_SCALE_TOL else 1.0
    ratio = st.swing_s / st.stance_s
    # The thesis' 60 % of stance is 0.9 × the reference walker's own swing/stance ratio (0.667): the baseline
    # lands a little before the user's heel strike.  Keep that proportion for this user.
    frac = float(np.clip(SWING_OF_USER * np.median(ratio), 0.3, 1.0))
    lo = float(np.clip(0.85 * np.min(st.swing_s), 0.1, 0.5))
    hi = float(np.clip(1.15 * np.max(st.swing_s), max(lo + 0.05, 0.3), 1.5))
    default_sw = float(np.clip(np.median(st.swing_s), 0.2, 0.8))
    kw = dict(thigh_offset_deg=offset, leg_scale=scale, swing_fraction=frac, min_swing_s=lo, max_swing_s=hi,
              midstance_knee_deg=knee_ms, cfg=cfg)
    c_thesis = clearance(data, knee_peak_deg=65.0, **kw)
    prof = {}
    n_eval = 0
    tune = bool(cfg["gait.tune_baseline"]) if cfg is not None and "gait.tune_baseline" in cfg else True
    if tune:
        # issue 22: search the whole profile on the user's own strides (baseline_tune)
        from services.acquisition import baseline_tune as bt

        ss, model = stride_set(data, thigh_offset_deg=offset, leg_scale=scale, midstance_knee_deg=knee_ms, cfg=cfg)
        best, _, n_eval = bt.tune(ss, model, min_swing_s=lo, max_swing_s=hi, knee0_rad=math.radians(TOE_OFF_KNEE_DEG),
                                  ankle0_rad=math.radians(TOE_OFF_ANKLE_DEG), limits=_limits(cfg))
        c = clearance(data, **{**kw, "swing_fraction": best.swing_of_user * ss.ratio}, profile=best)
        frac = float(np.clip(best.swing_of_user * ss.ratio, 0.3, 1.0))
        knee_peak = best.knee_peak_deg
        prof = dict(knee_peak_frac=best.knee_peak_frac, knee_hold_frac=best.knee_hold_frac,
                    ankle_peak_deg=best.ankle_peak_deg, ankle_peak_frac=best.ankle_peak_frac)
    else:
        # issue 14: the thesis' shape, the knee peak raised only as far as clearance needs
        knee_peak = 65.0
        c = c_thesis
        while c["p10_clearance_m"] < CLEARANCE_M and knee_peak < KNEE_PEAK_MAX_DEG:
            knee_peak += 1.0
            c = clearance(data, knee_peak_deg=knee_peak, **kw)
    c0 = clearance(data, midstance_knee_deg=knee_ms, cfg=cfg)
    return Fit(thigh_offset_deg=offset, leg_scale=scale, thigh_length_m=lp.thigh_length_m * scale,
               shank_length_m=lp.shank_length_m * scale, swing_fraction=frac, min_swing_s=lo, max_swing_s=hi,
               default_swing_s=default_sw, knee_peak_deg=knee_peak, strides=len(st.start),
               stride_s=float(np.median(st.stance_s + st.swing_s)), stance_s=float(np.median(st.stance_s)),
               swing_s=float(np.median(st.swing_s)), stance_frac=float(np.median(st.stance_s / (st.stance_s + st.swing_s))),
               thigh_range_deg=(float(np.percentile(thigh, 0.5)), float(np.percentile(thigh, 99.5))),
               hip_excursion_m=float(np.percentile(hip, 95) - np.percentile(hip, 5)), clearance=c, clearance_unfitted=c0,
               tuned=tune, profiles_evaluated=n_eval, clearance_untuned=c_thesis, **prof)


def warnings(f: Fit) -> list[str]:
    """Why the baseline cannot walk this gait, even fitted; empty if it should."""
    c = f.clearance
    out = []
    if c["strides_touching"] > 0.02 * c["strides"] or c["p10_clearance_m"] < 0.0:
        where = "mid-swing" if 0.3 <= c["swing_frac"] <= 0.7 else ("early swing" if c["swing_frac"] < 0.3 else "late swing")
        lead = (f"no minimum-jerk profile walks this gait cleanly: stride {c['stride']} misses "
                f"{1000 * -c['clearance_m']:.0f} mm at {100 * c['swing_frac']:.0f}% of swing; " if f.tuned else "")
        out.append(f"{lead}hip drops to {c['hip_m']:.3f} m at {where} ({100 * c['swing_frac']:.0f}% of swing, stride "
                   f"{c['stride']}); the leg needs {c['needs_hip_m']:.3f} m: the baseline's foot touches the ground "
                   f"in {c['strides_touching']} of {c['strides']} strides even with the fit ({f.summary()})")
    if f.tuned and not (c.get("within_limits", True) and c.get("landing_ok", True)):
        out.append(f"no minimum-jerk profile lands this gait at {2:.0f}° within the joint and velocity limits: the best "
                   f"found needs {c['knee_vel_max_dps']:.0f} °/s at the knee and {c['ankle_vel_max_dps']:.0f} °/s at the "
                   f"ankle, and lands within 2° in {100 * c['landing_share']:.0f}% of strides ({f.profile_label()})")
    if not 0.3 <= f.stance_frac <= 0.8:
        out.append(f"stance is {100 * f.stance_frac:.0f}% of the stride; a walking gait has 55–70%")
    if f.leg_scale in (0.85, 1.15):
        out.append(f"the stance hip height does not fit a leg within ±15% of {f.thigh_length_m / f.leg_scale:.2f} m "
                   "segments: check the hip_height_m column")
    return out


def _is_default(cfg, key: str) -> bool:
    try:
        return cfg[key] == cfg.param(key).default
    except Exception:   # noqa: BLE001 - a plain dict: treat a missing key as default
        return key not in cfg


def apply_fit(cfg, csv_path: str | Path | None = None, say: Callable[[str], None] | None = None) -> dict:
    """Fit to ``csv_path`` (default ``gait.user_gait_csv``) and set, in ``cfg``, every fitted key the user left at
    its default (``gait.fit = false`` turns this off).  Returns {"fit": Fit | None, "applied": {...}, "kept": {...},
    "warnings": [...]} and says the fit and any warning through ``say``."""
    from services.acquisition.user_gait_csv import load_user_gait_csv

    path = csv_path or cfg["gait.user_gait_csv"]
    out = {"fit": None, "applied": {}, "kept": {}, "warnings": []}
    if not path:
        return out
    data = load_user_gait_csv(path)
    f = fit(data, cfg)
    out["fit"] = f
    out["warnings"] = warnings(f)
    if bool(cfg["gait.fit"]):
        for k, v in f.config().items():
            if _is_default(cfg, k):
                cfg.set(k, v)
                out["applied"][k] = v
            else:
                out["kept"][k] = cfg[k]
    if say is not None:
        if bool(cfg["gait.fit"]):
            say(f"fitted to {Path(path).name}: {f.summary()}"
                + (f"; kept the values you set: {', '.join(f'{k}={v}' for k, v in out['kept'].items())}" if out["kept"] else ""))
        for w in out["warnings"]:
            say(f"warning: {Path(path).name}: {w}")
    return out


def fit_dict(f: Fit) -> dict:
    d = asdict(f)
    d["thigh_range_deg"] = list(f.thigh_range_deg)
    return d
