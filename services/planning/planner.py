"""The reactive swing planner (paper section II-C), and past the paper.

:class:`SwingPlanner` is a pure, deterministic object: every call of
:meth:`SwingPlanner.plan` takes the swing time, the joint states and the hip
forecast, and returns both joints as :class:`PiecewiseQuintic` s plus what the
planner saw (bounds, regions, path) for ``plan/bounds``.

``mode = "alternating"`` — the paper.  Ankle first, against the previous knee
trajectory (the minimum-jerk output on the first solve); then the knee against
the new ankle.  Each joint: IK bounds (eqs. 27–28) over the first half of the
remaining swing, regions + Dijkstra + buffer (eq. 29), the spline QP (eqs.
30–47).  A failed QP keeps the last valid trajectory of that joint ("reused").

``mode = "joint"`` — past the paper.  A short SQP over both joints at once
(36 coefficients): toe and heel heights are linearised about the current plan
(:class:`~services.planning.spline_qp.LinearClearance`) under a trust region,
and re-linearised until the true (nonlinear) clearance holds.  The alternation
can therefore no longer get stuck on a fixed other joint.

Both modes: when the hard problem is infeasible and ``soft_fallback`` is on,
the clearance / region bounds become soft (slack priced as an exact penalty,
:mod:`~services.planning.spline_qp`) so the plan moves towards safety instead of
keeping a stale trajectory (status "soft").
A clearance margin can grow with the forecast's standard deviation mapped
through the kinematics, σ_z = √((∂z/∂θh σθh)² + σ_zh²) (``uncertainty_margin``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from schemas.messages import JointBounds, PlanBounds
from services.common.knobs import Configurable, knob
from services.common.leg_model import LegParams, foot_heights, foot_heights_grads, foot_thigh_grads
from services.planning.ik_bounds import JointBoundSet, clip_intervals, joint_bounds, joint_bounds_compiled
from services.planning.minjerk import MinJerkParams, MinJerkPlanner, SwingPlan
from services.planning.regions import RegionPath, apply_buffer, choose_path
from services.common.safety import JointLimits, limits_from_config
from services.planning.spline import PiecewiseQuintic
from services.common.qp import SolverPool
from services.planning.spline_qp import (SLACK_TOL, AngleBounds, BoundaryConditions, HeelFirst, LinearClearance,
                                         SplineBasis, SplineCost, VelocityLimits, solve, stack)

MODES = ("alternating", "joint")


@dataclass(frozen=True)
class PlannerParams(Configurable):
    """The reactive planner's knobs; each field's key, default and unit are the registry's
    (``services/planning/params.py``), angles converted to radians."""

    mode: str = knob("planner.mode")
    kernel: str = knob("planner.kernel")                      # IK bounds: compiled or the numpy reference
    n_samples: int = knob("planner.n_samples")               # sample times over the remaining swing
    ground_fraction: float = knob("planner.ground_fraction")  # ground rows over this share of it
    buffer: float = knob("planner.buffer_deg", math.radians)  # eq. 29 θ⁰_buf
    jerk_weight: float = knob("planner.jerk_weight")          # w of eq. 34 (dimensionless, spline_qp.SplineCost)
    angle_reference: str = knob("planner.angle_reference")    # "zero": the paper's ∫θ²; "minjerk": ∫(θ − θ_mj)²
    region_volume_weight: float = knob("planner.region_volume_weight")
    soft_fallback: bool = knob("planner.soft_fallback")
    uncertainty_margin: str = knob("planner.uncertainty_margin")   # auto = on in joint mode
    uncertainty_k: float = knob("planner.uncertainty_k")      # margin = k σ_z
    clearance_buffer_m: float = knob("planner.clearance_buffer_m")          # joint mode
    alternating_clearance_m: float = knob("planner.alternating_clearance_m")  # alternating, on the IK bounds
    clearance_ramp_s: float = knob("planner.clearance_ramp_s")  # 0 = eq. 29 sine, else ramp, then hold
    min_horizon_s: float = knob("planner.min_horizon_s")      # below this remaining time the last plan is held
    sqp_iters: int = knob("planner.sqp_iters")
    sqp_tol_m: float = knob("planner.sqp_tol_m")              # accept the SQP iterate once within this
    trust_region: float = knob("planner.trust_region_deg", math.radians)
    initial_state: str = knob("planner.initial_state")        # "plan": the plan in force; "measured": the paper
    hip_persistence: bool = knob("planner.hip_persistence")   # a hip below its GP prior stays below (plan())
    drop_extrapolation_s: float = knob("planner.drop_extrapolation_s")   # … and keeps falling this long
    heel_first_frac: float = knob("planner.heel_first_frac")  # from this fraction of the swing on, pitch ≥ …
    heel_first_pitch: float = knob("planner.heel_first_pitch_deg", math.radians)   # … this (0 frac = off)
    reseed: float = knob("planner.reseed_deg", math.radians)  # "plan": re-seed beyond this deviation

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"planner mode must be one of {MODES}, got {self.mode!r}")
        if self.angle_reference not in ("zero", "minjerk"):
            raise ValueError(f"angle_reference must be 'zero' or 'minjerk', got {self.angle_reference!r}")
        if self.uncertainty_margin not in ("auto", "on", "off"):
            raise ValueError(f"uncertainty_margin must be auto/on/off, got {self.uncertainty_margin!r}")
        if self.initial_state not in ("plan", "measured"):
            raise ValueError(f"initial_state must be 'plan' or 'measured', got {self.initial_state!r}")
        if self.n_samples < 4:
            raise ValueError(f"n_samples must be ≥ 4, got {self.n_samples}")

    @property
    def use_uncertainty(self) -> bool:
        if self.uncertainty_margin == "auto":
            return self.mode == "joint"
        return self.uncertainty_margin == "on"


@dataclass
class JointPlanBounds:
    """What one joint's planning saw: IK bounds, regions and the chosen path (alternating)."""

    bounds: JointBoundSet
    path: RegionPath | None
    lower: np.ndarray       # applied in the QP (rad), NaN where none
    upper: np.ndarray

    def to_msg(self) -> JointBounds:
        deg = lambda a: np.degrees(np.asarray(a, float)).tolist()  # noqa: E731
        b = self.bounds
        ground = b.ground
        mask = lambda a: np.where(ground, a, np.nan)  # noqa: E731
        n = ground.size
        rl, ru, path = [], [], []
        if self.path is not None:
            for r in self.path.regions:
                lo = np.full(n, np.nan)
                hi = np.full(n, np.nan)
                lo[r.k0:r.k1] = r.lo
                hi[r.k0:r.k1] = r.hi
                rl.append(deg(lo))
                ru.append(deg(hi))
            path = list(self.path.path)
        return JointBounds(toe_lower=deg(mask(b.toe.lower)), toe_upper=deg(mask(b.toe.upper)),
                           heel_lower=deg(mask(b.heel.lower)), heel_upper=deg(mask(b.heel.upper)),
                           region_lower=rl, region_upper=ru, path=path,
                           lower=deg(self.lower), upper=deg(self.upper))


@dataclass
class PlanResult:
    knee: PiecewiseQuintic
    ankle: PiecewiseQuintic
    status: str                        # ok, reused, soft (PlanStatus of schemas.messages)
    swing_time_s: float
    swing_duration_s: float
    sample_s: np.ndarray
    knee_bounds: JointPlanBounds | None = None
    ankle_bounds: JointPlanBounds | None = None
    qp_ms: float = 0.0                 # time inside piqp, all QPs of this cycle
    n_qp: int = 0
    cycle_ms: float = 0.0
    clearance_min_m: float = float("nan")   # predicted (forecast mean) min toe/heel height, ground samples
    note: str = ""
    reference: SwingPlan | None = None
    detail: dict = field(default_factory=dict)

    def bounds_msg(self, t: float, swing: int) -> PlanBounds | None:
        if self.knee_bounds is None or self.ankle_bounds is None:
            return None
        ref = self.reference
        return PlanBounds(t=t, sample_s=self.sample_s.tolist(), knee=self.knee_bounds.to_msg(),
                          ankle=self.ankle_bounds.to_msg(), swing=swing,
                          minjerk_knee_deg=np.degrees(ref.knee.eval(self.sample_s)).tolist() if ref else [],
                          minjerk_ankle_deg=np.degrees(ref.ankle.eval(self.sample_s)).tolist() if ref else [])


def _state3(x: Sequence[float], fallback: PiecewiseQuintic | None, t: float, name: str,
            fallback_acc: float | None = None) -> tuple[float, float, float]:
    x = tuple(float(v) for v in x)
    if len(x) not in (2, 3):
        raise ValueError(f"{name} state must be (θ, ω) or (θ, ω, α), got {len(x)} values")
    if len(x) == 2:
        # the commanded acceleration of the plan in force keeps the command C²
        if fallback_acc is not None:
            a = fallback_acc
        else:
            a = fallback.eval(t, 2) if fallback is not None else 0.0
        x = x + (float(a),)
    if not all(math.isfinite(v) for v in x):
        raise ValueError(f"{name} state must be finite, got {x}")
    return x


def _knots4(t0: float, tf: float) -> np.ndarray:
    """``np.linspace(t0, tf, 4)``, the same arithmetic (i·step + t0, the last knot tf) without its overhead."""
    step = (tf - t0) / 3
    return np.array([0.0 * step + t0, 1.0 * step + t0, 2.0 * step + t0, tf])


class SwingPlanner:
    """The reactive planner. Deterministic; keeps the last valid plan of the current swing."""

    def __init__(self, leg: LegParams | None = None, params: PlannerParams | None = None,
                 minjerk: MinJerkPlanner | None = None,
                 limits: tuple[JointLimits, JointLimits] | None = None):
        self.leg = leg or LegParams()
        self.p = params or PlannerParams()
        self.minjerk = minjerk or MinJerkPlanner()
        self.knee_lim, self.ankle_lim = limits or limits_from_config()
        self.qp_failures = 0
        self.soft_count = 0
        self.cycles = 0
        self._pool = SolverPool()        # piqp solvers reused across cycles, one per QP shape
        self._joint_bounds = joint_bounds
        if self.p.kernel == "compiled":
            try:
                from services.common.jit import warm

                warm()                   # compiled at install; loaded here, never in a cycle
                self._joint_bounds = joint_bounds_compiled
            except ImportError as e:     # an environment without numba: say so, plan with the reference
                import logging

                logging.getLogger("swingsafe.planning").warning("compiled IK bounds unavailable (%s): reference", e)
        self.reset()

    @classmethod
    def from_config(cls, cfg: Mapping[str, object]) -> "SwingPlanner":
        return cls(LegParams.from_config(cfg), PlannerParams.from_config(cfg),
                   MinJerkPlanner.from_config(cfg), limits_from_config(cfg))

    # ------------------------------------------------------------ swing bookkeeping
    def reset(self) -> None:
        self.reference: SwingPlan | None = None
        self.knee: PiecewiseQuintic | None = None
        self.ankle: PiecewiseQuintic | None = None
        self._last_t = -math.inf
        self._duration = float("nan")
        self._needs_slack: dict[str, bool] = {}     # per joint (or "both"): the last solve needed slack

    def start_swing(self, swing_duration_s: float, knee_state, ankle_state, swing_time_s: float = 0.0) -> SwingPlan:
        """Begin a swing: the minimum-jerk plan is the reference and the first 'previous' trajectory."""
        ks = tuple(knee_state)[:3]
        as_ = tuple(ankle_state)[:3]
        ref = self.minjerk.replan(swing_time_s, swing_duration_s, ks, as_)
        self.reference = ref
        self.knee, self.ankle = ref.knee, ref.ankle
        self._last_t = swing_time_s
        self._duration = swing_duration_s
        return ref

    @property
    def p_final(self) -> tuple[float, float]:
        mp: MinJerkParams = self.minjerk.p
        return mp.knee_final, mp.ankle_final

    # ------------------------------------------------------------ the cycle
    def plan(self, swing_time_s: float, swing_duration_s: float, knee_state, ankle_state,
             forecast_times, thigh_mean, thigh_std, height_mean, height_std,
             with_bounds: bool = True, height_prior=None, height_rate: float | None = None) -> PlanResult:
        """One 100 Hz planning cycle. Angles rad, heights m, times s (swing time).

        ``*_state`` is (θ, ω[, α]); without α the plan in force gives it.  The
        forecast arrays (same length ≥ 1) are interpolated onto the sample times.

        ``height_prior`` (optional, same length) is the GP's unconditioned mean.  With
        ``hip_persistence`` the hip height planned against is
        min(forecast, prior + d), d = the current height − the prior now: a GP trained on
        normal walking reverts a lowered hip to normal within one lengthscale (≈ 50–80 ms),
        but an elicited drop lasts 100–250 ms, so a drop is assumed to persist.  A hip
        above its prior changes nothing.  With ``height_rate`` (the measured dz_h/dt, m/s),
        a deviation that is still growing keeps growing for ``drop_extrapolation_s``.
        """
        tic = time.perf_counter()
        t0, tf = float(swing_time_s), float(swing_duration_s)
        if not (math.isfinite(t0) and math.isfinite(tf) and tf > 0 and t0 >= 0):
            raise ValueError(f"SwingPlanner.plan: bad swing time {t0} / duration {tf}")
        fc = [np.atleast_1d(np.asarray(a, float)) for a in
              (forecast_times, thigh_mean, thigh_std, height_mean, height_std)]
        if fc[0].size == 0 or any(a.shape != fc[0].shape for a in fc):
            raise ValueError("SwingPlanner.plan: forecast arrays must be non-empty and of one length")
        if not np.isfinite(np.concatenate(fc, axis=None)).all():
            raise ValueError("SwingPlanner.plan: forecast contains NaN or inf")
        if (fc[0][1:] <= fc[0][:-1]).any():          # np.diff(t) <= 0 anywhere
            raise ValueError("SwingPlanner.plan: forecast times must increase")
        new_swing = (self.reference is None or t0 < self._last_t - 1e-9
                     or abs(tf - self._duration) > 1e-9)
        if new_swing:
            ks = tuple(knee_state) + (0.0,) * (3 - len(knee_state))
            as_ = tuple(ankle_state) + (0.0,) * (3 - len(ankle_state))
            self.start_swing(tf, ks, as_, t0)
        ks = self._initial(knee_state, self.knee, t0, "knee")
        as_ = self._initial(ankle_state, self.ankle, t0, "ankle")
        self._last_t = t0
        self.cycles += 1

        if tf - t0 < self.p.min_horizon_s:
            return self._finish(PlanResult(self.knee, self.ankle, "ok", t0, tf, np.zeros(0),
                                           reference=self.reference,
                                           note="landing: remaining swing too short to replan"), tic)

        n = self.p.n_samples
        ts = t0 + (tf - t0) * np.arange(1, n + 1) / n
        ground = ts <= t0 + self.p.ground_fraction * (tf - t0) + 1e-12
        ft, th_m, th_s, zh_m, zh_s = fc
        thigh = np.interp(ts, ft, th_m)
        if height_prior is not None and self.p.hip_persistence:
            prior = np.asarray(height_prior, float).ravel()
            if prior.shape != ft.shape or not np.isfinite(prior).all():
                raise ValueError("SwingPlanner.plan: height_prior must be finite and match the forecast times")
            # the samples, then t0 and t0 + h, in one interpolation per curve
            h = 1e-3
            tq = np.empty(n + 2)
            tq[:n] = ts
            tq[n] = t0
            tq[n + 1] = t0 + h
            zq = np.interp(tq[:n + 1], ft, zh_m)
            pq = np.interp(tq, ft, prior)
            zh = zq[:n]
            d = float(zq[n] - pq[n])
            if height_rate is not None and math.isfinite(height_rate) and self.p.drop_extrapolation_s > 0:
                prior_rate = (pq[n + 1] - pq[n]) / h
                rate = min(float(height_rate) - float(prior_rate), 0.0)
                dev = d + rate * np.minimum(ts - t0, self.p.drop_extrapolation_s)
            else:
                dev = d
            zh = np.minimum(zh, pq[:n] + dev)
        else:
            zh = np.interp(ts, ft, zh_m)
        sth = np.interp(ts, ft, th_s)
        szh = np.interp(ts, ft, zh_s)
        knots = _knots4(t0, tf)
        # heel first: from heel_first_frac of the swing on, foot pitch θh − θk + θa ≥ heel_first_pitch
        hf = ts >= self.p.heel_first_frac * tf - 1e-12 if self.p.heel_first_frac > 0 else np.zeros(n, bool)
        if self.p.mode == "alternating":
            res = self._alternating(t0, tf, ts, ground, knots, thigh, zh, sth, szh, ks, as_, with_bounds, hf)
        else:
            res = self._joint(t0, tf, ts, ground, knots, thigh, zh, sth, szh, ks, as_, with_bounds, hf)
        # the predicted clearance of what we return (forecast mean), over the ground samples
        if "knee_vals" in res.detail:
            kv, av = res.detail.pop("knee_vals")[ground], res.detail.pop("ankle_vals")[ground]
        else:
            kv, av = res.knee.eval(ts[ground]), res.ankle.eval(ts[ground])
        if kv.size:
            z = np.minimum(*foot_heights(self.leg, thigh[ground], zh[ground], kv, av))
            res.clearance_min_m = float(z.min())
        return self._finish(res, tic)

    def _initial(self, measured, plan: PiecewiseQuintic | None, t0: float, name: str) -> tuple[float, float, float]:
        """The QP's start state (eqs. 37–39).

        The paper starts each replan from the measured joint state.  Its joints tracked
        well; a PD drive lags its command (here 5–15° at the knee in early swing), and
        re-starting every 10 ms from where the joint *is* resets that error, so the lag
        compounds and the knee never reaches its planned flexion.  ``initial_state = plan``
        continues the commanded trajectory instead (the tracking loop owns the error, as
        in MPC with a low-level servo) and re-seeds from the measurement only when the
        joint is more than ``reseed`` away from its command (a collision, a catch).
        """
        cmd = plan.state(t0) if plan is not None else None      # (θ, θ̇, θ̈) of the command now
        x = _state3(measured, plan, t0, name, cmd[2] if cmd is not None else None)
        if self.p.initial_state == "plan" and cmd is not None:
            if abs(cmd[0] - x[0]) <= self.p.reseed and all(math.isfinite(v) for v in cmd):
                return cmd
        return x

    def _finish(self, res: PlanResult, tic: float) -> PlanResult:
        res.cycle_ms = (time.perf_counter() - tic) * 1e3
        if res.status == "soft":
            self.soft_count += 1
        return res

    # ------------------------------------------------------------ margins
    def _sigma_z(self, thigh, zh, sth, szh, knee, ankle) -> np.ndarray:
        """Std of toe/heel height from the forecast std, through the kinematics (worse of the two)."""
        out = np.zeros_like(thigh)
        for dth in foot_thigh_grads(self.leg, thigh, knee, ankle):          # toe, heel
            out = np.maximum(out, np.hypot(dth * sth, szh))
        return out

    def _clearance_profile(self, ts, t0: float, tf: float) -> np.ndarray:
        """Shape (0…1) of the required clearance over the samples.

        Eq. 29's half sine (``clearance_ramp_s = 0``) is zero now and at landing and
        small for the next few tens of ms, which is when a fast hip drop has to be met
        (the joints cannot react sooner).  A ramp reaches full clearance within
        ``clearance_ramp_s`` and holds it (the ground rows end at half the remaining swing).
        """
        if self.p.clearance_ramp_s <= 0:
            span = max(tf - t0, 1e-9)
            return np.sin(np.pi * np.minimum(np.maximum((ts - t0) / span, 0), 1))
        return np.minimum(np.maximum((ts - t0) / self.p.clearance_ramp_s, 0.0), 1.0)

    def _margin(self, thigh, zh, sth, szh, knee, ankle) -> np.ndarray:
        if not self.p.use_uncertainty:
            return np.zeros_like(thigh)
        return self.p.uncertainty_k * self._sigma_z(thigh, zh, sth, szh, knee, ankle)

    # ------------------------------------------------------------ one QP
    def _solve(self, basis: SplineBasis, cost: SplineCost, bc: BoundaryConditions, hard, soft, key: str):
        """Solve eqs. 34–47 with the constraints ``hard`` (a list, or None: no hard problem) or, with soft
        fallback, ``soft`` (the same with the clearance / region rows on exact-penalty slacks).

        The soft problem returns the hard solution whenever there is one (spline_qp's docstring), so
        it alone would do; it is the larger QP, though, so it is solved first only where the hard
        problem is likely infeasible: when this joint's (``key``) previous solve of the swing needed
        slack.  Otherwise the hard problem goes first, and the soft one only if it fails.
        Returns (solution or None, QPs solved, ms in piqp).
        """
        sol, n_qp, ms = None, 0, 0.0
        if hard is not None and not (soft is not None and self._needs_slack.get(key, False)):
            sol = solve(self._pool, basis, stack(basis, cost, bc, hard, soft=False))
            n_qp, ms = 1, sol.solve_ms
            if sol.ok or soft is None:
                self._needs_slack[key] = False
                return sol, n_qp, ms
        if soft is not None:
            sol = solve(self._pool, basis, stack(basis, cost, bc, soft, soft=True))
            n_qp, ms = n_qp + 1, ms + sol.solve_ms
            self._needs_slack[key] = sol.ok and sol.slack_max > SLACK_TOL
        return sol, n_qp, ms

    # ------------------------------------------------------------ one joint (alternating)
    def _solve_joint(self, joint: str, t0, tf, ts, ground, basis: SplineBasis, thigh, zh, other_vals, margin,
                     state, final, ref: PiecewiseQuintic, last: PiecewiseQuintic, hf=None, tq=None):
        """One joint's IK bounds (eqs. 27–28), regions and path (eq. 29) and spline QP (eqs. 30–47).

        ``basis`` holds the cycle's QP blocks (shared by both joints); ``tq``: the samples followed by
        the cost's Gauss–Legendre nodes, where the reference is evaluated in one go.
        """
        lim = self.knee_lim if joint == "knee" else self.ankle_lim
        bset = self._joint_bounds(self.leg, joint, thigh, zh, other_vals, lim.lo, lim.hi, ground, margin)
        if hf is not None and hf.any():
            # heel first, given the other joint: ankle ≥ φ_min − θh + θk, knee ≤ θh + θa − φ_min
            if joint == "ankle":
                floor, ceil = np.where(hf, self.p.heel_first_pitch - thigh + other_vals, -np.inf), np.inf
            else:
                floor, ceil = -np.inf, np.where(hf, thigh + other_vals - self.p.heel_first_pitch, np.inf)
            lo_, hi_ = clip_intervals(bset.intervals_lo, bset.intervals_hi, floor, ceil)
            bset = JointBoundSet(bset.joint, bset.ground, bset.toe, bset.heel, lo_, hi_)
        n = ts.size
        ref_gl = None
        if self.p.angle_reference == "minjerk":
            if tq is None:
                tq = np.concatenate([ts, basis.gl_times])
            rv = ref.eval_array(tq)
            ref_vals, ref_gl = rv[:n], rv[n:]
        else:
            ref_vals = np.zeros_like(ts)
        path = choose_path(ts, bset.intervals_lo, bset.intervals_hi, state[0], final, ref_vals, t0, tf,
                           self.p.buffer, self.p.region_volume_weight)
        # eq. 34 (angle about the reference + jerk), eqs. 39–47, bounds eqs. 35–38 at the samples
        cost = SplineCost([ref_gl])
        bc = BoundaryConditions([state], [final])
        lower, upper = path.lower, path.upper
        hard = [AngleBounds(0, lower, upper), VelocityLimits(0, lim.vel)] if path.ok else None
        soft = None
        if self.p.soft_fallback:
            if not path.ok:
                lower, upper = self._soft_targets(joint, bset, ts, thigh, zh, other_vals, margin, ref_vals, lim,
                                                  t0, tf)
            # the path's bounds on exact-penalty slacks, the joint and velocity limits hard
            soft = [AngleBounds(0, lim.lo, lim.hi), VelocityLimits(0, lim.vel), AngleBounds(0, lower, upper, soft=True)]
        sol, n_qp, qp_ms = self._solve(basis, SplineCost([ref_gl]), BoundaryConditions([state], [final]),
                                       hard, soft, joint)
        status = "soft" if sol is not None and sol.ok and (not path.ok or sol.slack_max > SLACK_TOL) else "ok"
        if sol is None or not sol.ok:
            self.qp_failures += 1
            spline, status = last, "reused"
            vals = last.eval_array(ts)
        else:
            spline = basis.spline(sol.x)
            vals = basis.R0 @ sol.x                      # θ at the samples, from the cached rows
        info = JointPlanBounds(bset, path, lower, upper)
        return spline, status, info, qp_ms, n_qp, path.reason, vals

    def _soft_targets(self, joint, bset, ts, thigh, zh, other, margin, ref_vals, lim, t0, tf):
        """Per-sample bounds for the soft solve when no region path exists.

        At each sample: the valid interval nearest the reference, or — where no
        angle clears the ground — the angle with the most clearance.
        """
        L, H = bset.intervals_lo, bset.intervals_hi
        ok = ~np.isnan(L)
        has = ok.any(axis=1)
        r = ref_vals[:, None]
        # distance of the reference to each interval; padding never wins the argmin
        d = np.maximum(np.maximum(L - r, r - H), 0.0)
        d[~ok] = np.inf
        j = d.argmin(axis=1)
        rows = np.arange(ts.size)
        lo = L[rows, j]
        hi = H[rows, j]
        if not has.all():
            # no valid angle: the grid angle with the most clearance, both feet, per sample
            k = np.flatnonzero(~has)
            grid = np.linspace(lim.lo, lim.hi, 49)
            zeff = (zh[k] - margin[k])[:, None]
            th, ot = thigh[k][:, None], other[k][:, None]
            if joint == "knee":
                z = np.minimum(*foot_heights(self.leg, th, zeff, grid, ot))
            else:
                z = np.minimum(*foot_heights(self.leg, th, zeff, ot, grid))
            best = grid[z.argmax(axis=1)]
            lo[k] = best
            hi[k] = best
        return apply_buffer(ts, lo, hi, self.p.buffer, t0, tf)

    def _alternating(self, t0, tf, ts, ground, knots, thigh, zh, sth, szh, ks, as_, with_bounds, hf) -> PlanResult:
        kF, aF = self.p_final
        ref = self.reference
        knee_prev, ankle_prev = PiecewiseQuintic.eval_pair(self.knee, self.ankle, ts)
        margin = self._margin(thigh, zh, sth, szh, knee_prev, ankle_prev)
        if self.p.alternating_clearance_m > 0:
            margin = margin + self.p.alternating_clearance_m * self._clearance_profile(ts, t0, tf)
        # one coefficient layout for both joints: the sample rows are built once per cycle
        basis = SplineBasis(knots, ts, tf, self.p.jerk_weight)
        tq = np.concatenate([ts, basis.gl_times])   # where both references are evaluated
        ankle, st_a, info_a, qa, na, why_a, ankle_vals = self._solve_joint(
            "ankle", t0, tf, ts, ground, basis, thigh, zh, knee_prev, margin, as_, aF, ref.ankle, self.ankle, hf, tq)
        knee, st_k, info_k, qk, nk, why_k, knee_vals = self._solve_joint(
            "knee", t0, tf, ts, ground, basis, thigh, zh, ankle_vals, margin, ks, kF, ref.knee, self.knee, hf, tq)
        statuses = (st_a, st_k)
        status = "reused" if "reused" in statuses else ("soft" if "soft" in statuses else "ok")
        if st_a != "reused":
            self.ankle = ankle
        if st_k != "reused":
            self.knee = knee
        note = "; ".join(f"{j}: {w}" for j, w in (("ankle", why_a), ("knee", why_k)) if w)
        return PlanResult(self.knee, self.ankle, status, t0, tf, ts, info_k, info_a, qa + qk, na + nk,
                          reference=ref, note=note,
                          detail={"ankle": st_a, "knee": st_k, "knee_vals": knee_vals, "ankle_vals": ankle_vals})

    # ------------------------------------------------------------ both joints (joint)
    def _joint(self, t0, tf, ts, ground, knots, thigh, zh, sth, szh, ks, as_, with_bounds, hf) -> PlanResult:
        p = self.p
        kF, aF = self.p_final
        ref = self.reference
        use_ref = p.angle_reference == "minjerk"
        # one 36-variable QP per SQP iterate: eq. 34 for both joints, eqs. 39–47 each, velocity
        # limits, heel first, the trust region and the linearised toe/heel clearance
        basis = SplineBasis(knots, ts, tf, p.jerk_weight, joints=2)     # knee = 0, ankle = 1
        gl = basis.gl_times              # the same nodes for both joints (one knot vector)
        cost = SplineCost([ref.knee.eval_array(gl) if use_ref else None,
                           ref.ankle.eval_array(gl) if use_ref else None])
        bc = BoundaryConditions([ks, as_], [kF, aF])
        # heel first: −θk + θa ≥ φ_min − θh (linear, exact)
        heel_first = [HeelFirst(hf, self.p.heel_first_pitch - thigh[hf])] if hf.any() else []
        shape = self._clearance_profile(ts, t0, tf)
        thg, zhg = thigh[ground], zh[ground]
        knee_lin, ankle_lin = PiecewiseQuintic.eval_pair(self.knee, self.ankle, ts)
        qp_ms, n_qp, soft_used, best = 0.0, 0, False, None
        best_splines = None
        violation = float("inf")
        for _ in range(max(1, p.sqp_iters)):
            # the fixed buffer follows eq. 29's sine (zero now and at landing); the uncertainty
            # margin does not need it, as the forecast std is itself ≈ 0 now and grows with horizon
            margin = p.clearance_buffer_m * shape + self._margin(thigh, zh, sth, szh, knee_lin, ankle_lin)
            mg = margin[ground]
            cons = [VelocityLimits(0, self.knee_lim.vel), VelocityLimits(1, self.ankle_lim.vel)] + heel_first
            for j, (lin, lim) in enumerate(((knee_lin, self.knee_lim), (ankle_lin, self.ankle_lim))):
                # the trust region, inside the joint limits
                cons.append(AngleBounds(j, np.minimum(np.maximum(lin - p.trust_region, lim.lo), lim.hi),
                                        np.minimum(np.maximum(lin + p.trust_region, lim.lo), lim.hi)))
            if ground.any():
                kg, ag = knee_lin[ground], ankle_lin[ground]
                for z, gk, ga in foot_heights_grads(self.leg, thg, zhg, kg, ag):      # toe, heel
                    cons.append(LinearClearance(ground, gk, ga, mg - z + gk * kg + ga * ag))
            sol, k, ms = self._solve(basis, cost, bc, cons, cons if p.soft_fallback else None, "both")
            qp_ms += ms
            n_qp += k
            if sol is None or not sol.ok:
                break
            soft_used = soft_used or sol.slack_max > SLACK_TOL
            best = sol
            best_splines = basis.spline(sol.x, 0), basis.spline(sol.x, 1)
            knee_lin, ankle_lin = PiecewiseQuintic.eval_pair(*best_splines, ts)
            if ground.any():
                kg, ag = knee_lin[ground], ankle_lin[ground]
                z = np.minimum(*foot_heights(self.leg, thg, zhg, kg, ag))
                violation = float(np.max(mg - z))
            else:
                violation = 0.0
            if violation <= p.sqp_tol_m:
                break
        if best is None:
            self.qp_failures += 1
            status = "reused"
        else:
            self.knee, self.ankle = best_splines
            status = "soft" if soft_used else "ok"
        # knee_lin / ankle_lin are the returned plan at the samples (the last accepted iterate,
        # or the plan in force when none was): plan() and the bounds below reuse them
        res = PlanResult(self.knee, self.ankle, status, t0, tf, ts, qp_ms=qp_ms, n_qp=n_qp, reference=ref,
                         detail={"sqp_violation_m": violation, "knee_vals": knee_lin, "ankle_vals": ankle_lin})
        if with_bounds:
            # IK bounds of each joint given the other's new plan: for the dashboard, not the QP
            kvals, avals = knee_lin, ankle_lin
            m0 = np.zeros_like(ts)
            jb = self._joint_bounds
            bk = jb(self.leg, "knee", thigh, zh, avals, self.knee_lim.lo, self.knee_lim.hi, ground, m0)
            ba = jb(self.leg, "ankle", thigh, zh, kvals, self.ankle_lim.lo, self.ankle_lim.hi, ground, m0)
            nan = np.full(ts.size, np.nan)
            res.knee_bounds = JointPlanBounds(bk, None, nan, nan)
            res.ankle_bounds = JointPlanBounds(ba, None, nan, nan)
        return res
