"""The constrained EKF of paper section II-A (eqs. 1–23), as a pure object.

State x = [q (w, x, y, z), p, ṗ] of the thigh IMU (10 values): R_OI(q) maps IMU
to world coordinates, p is the IMU origin in the *step frame* (ground z = 0,
the stance toe at the origin, re-anchored at each stance; ARCHITECTURE.md).

One :meth:`LegEKF.step` per 1 kHz sample:

1. **predict** (eqs. 1–4): the gyro is integrated exactly with the quaternion
   exponential map (f_gyro), then position and velocity follow eq. 1 with
   R_OI(q_{t−1}); Q_t = ∂f/∂u diag(σ_ω², σ_a²) ∂f/∂uᵀ (eq. 2).
2. **update** (eqs. 5–15), one stacked update with the Joseph form:
   the normalised accelerometer against the third row of R_OI (eq. 8), the
   LIDAR beam length to the ground (eq. 10), and in stance the toe at the
   origin (eq. 12), active from ``toe_delay_s`` after stance onset until
   toe-off.  R is eq. 14 in swing and eq. 15 in stance.  Every innovation is
   gated by its Mahalanobis distance first.
3. **project** (eqs. 16–23): unit quaternion, zero yaw, in stance toe x, y = 0,
   toe and heel z ≥ 0 (see :mod:`services.estimation.projection`).

Deviations from the paper, and why:

* The tilt noise of eq. 8 is σ_a/g (the accelerometer is normalised, so h1 and
  z1 are unit vectors).  In the thigh's sagittal axes (x, z) it is inflated by
  (``accel_dyn_gain``·|‖a‖ − g| + ``accel_gyro_gain``·‖ω‖)/g, scaled by
  √(τ/Δt) for the correlation time τ of the thigh's own acceleration: that
  acceleration lies in the sagittal plane and is not white noise, so it would
  otherwise be read as pitch.  The lateral axis keeps σ_a/g and observes roll.
* Zero yaw (eq. 17) is imposed on the *thigh* frame, R_OI R_TIᵀ; with the
  default IMU mounting (R_TI = I) it is exactly eq. 17.
* Eq. 18 (toe x, y = 0) uses the same window as eq. 12: before foot-flat the
  toe is not yet at its stance position.
* Σ is kept on the tangent space of the unit quaternion (Σ q = ε q): the
  homogeneous R(q) of the leg model gives every Jacobian a radial part, and
  without this the Σ⁻¹-metric projection of eq. 16 moves position and tilt
  (the tilt then failed to converge at all in the tests).
* At each stance onset (landing) ``impact_sigma_v`` is added to the velocity
  std: an impact changes the thigh's velocity faster than the IMU follows.
* A load dip shorter than ``min_swing_s`` does not end the stance.
* Robustness (issue 4): invalid inputs are rejected before the update, gated
  innovations are counted, and a diverged filter (non-finite, position std
  above a bound, or one sensor gated for too long) is re-initialised at the
  next stance.

Cost (the step's budget is 150 µs at p99, ``bench/bench_estimation.py``): the per-step kinematics use
the leg model's scalar fast path (``quat_to_rot9``, ``drot_vec_dq_rows``, ``LegModel.imu_frame_points_fast``
…; tested equal to its vectorised FK and Jacobians), small quantities are Python floats, and each stage is
a handful of numpy calls on preallocated buffers: the prediction is one product
[F B] blockdiag(Σ, σ²) [F B]ᵀ (eqs. 2, 4), the stacked update one Cholesky solve, and the projection
(see :mod:`~services.estimation.projection`) solves its 2×2 to 6×6 systems in closed form.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from services.common.knobs import Configurable, fixed, knob
from services.common.leg_model import (LegModel, LegParams, drot_vec_dq_rows, drot_vec_dq_z, quat_to_rot, quat_to_rot9,
                                       rot9_apply, rot_to_quat, rpy_matrix)
from services.estimation.tilt import GravityTracker, foot_flat_quat, pitch_error_deg
from services.estimation.predict import (_FB_BLOCKS, _M_IDX, _Block, _m_index, _m_scale, _quat_step, dynamics,  # noqa: F401
                                        predict_values, quat_exp, quat_exp_jacobian, quat_left, quat_right)
from services.estimation.projection import Projector, spd_solve  # noqa: F401
from services.estimation.update import (_EPS_RADIAL, _P_ROWS, _ZERO6, _inv_norm, _mahalanobis,  # noqa: F401
                                       _mahalanobis3, gate_blocks, stacked_update)

G = 9.81
N = 10
IQ, IP, IV = slice(0, 4), slice(4, 7), slice(7, 10)
E_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class EKFParams(Configurable):
    """Tuning of :class:`LegEKF`, SI units and radians; keys, defaults and units in
    ``services/estimation/params.py``."""

    sigma_gyro: float = knob("ekf.sigma_gyro_rps")        # σ_ω (eq. 2)
    sigma_accel: float = knob("ekf.sigma_accel_mps2")     # σ_a (eqs. 2, 8)
    sigma_lidar: float = knob("ekf.sigma_lidar_m")        # σ_ℓ (eqs. 14-15)
    sigma_foot: float = knob("ekf.sigma_foot_m")          # σ_f (eq. 15)
    accel_dyn_gain: float = knob("ekf.accel_dyn_gain")
    accel_gyro_gain: float = knob("ekf.accel_gyro_gain")
    accel_corr_time_s: float = knob("ekf.accel_corr_time_s")
    use_lidar: bool = knob("ekf.use_lidar")
    lidar_min_m: float = knob("ekf.lidar_min_m")
    lidar_max_m: float = knob("ekf.lidar_max_m")
    gyro_range: float = knob("ekf.gyro_range_dps", math.radians)
    accel_range: float = knob("ekf.accel_range_mps2")
    toe_delay_s: float = knob("ekf.toe_delay_s")
    min_swing_s: float = knob("ekf.min_swing_s")
    projection_solver: str = knob("ekf.projection_solver")
    impact_sigma_v: float = knob("ekf.impact_sigma_v_mps")
    gate_accel: float = knob("ekf.gate_accel")
    gate_lidar: float = knob("ekf.gate_lidar")
    gate_toe: float = knob("ekf.gate_toe")
    max_pos_std_m: float = knob("ekf.max_pos_std_m")
    max_consecutive_rejections: int = knob("ekf.max_consecutive_rejections")
    init_sigma_tilt: float = knob("ekf.init_sigma_tilt_deg", math.radians)
    init_sigma_pos: float = knob("ekf.init_sigma_pos_m")
    init_sigma_vel: float = knob("ekf.init_sigma_vel_mps")
    dt: float = fixed(1e-3, "the sensors' 1 kHz sample period, not a tuning choice")
    gravity: float = fixed(G, "physics")

    def replace(self, **kw) -> "EKFParams":
        d = dict(self.__dict__)
        d.update(kw)
        return EKFParams(**d)


def ekf_leg_params(cfg: Mapping[str, object]) -> LegParams:
    """The EKF's leg model: ``leg.*`` plus the LIDAR calibration ``ekf.lidar_*_corr_*``."""
    lp = LegParams.from_config(cfg)
    rpy = np.add(lp.lidar_rpy_deg, cfg.get("ekf.lidar_rpy_corr_deg", (0.0, 0.0, 0.0)))
    off = np.add(lp.lidar_offset_m, cfg.get("ekf.lidar_offset_corr_m", (0.0, 0.0, 0.0)))
    return lp.replace(lidar_rpy_deg=tuple(float(v) for v in rpy), lidar_offset_m=tuple(float(v) for v in off))


# ---------------------------------------------------------------- stance detection

class StanceDetector:
    """Stance from the load cell, |F_z| with hysteresis, as a prosthesis controller does.

    Stance starts when |F_z| rises above ``on_n`` and ends (toe-off) when it
    falls below ``off_n``; the gap keeps a noisy load from chattering.
    Non-finite readings keep the previous phase.
    """

    def __init__(self, on_n: float = 80.0, off_n: float = 30.0):
        if off_n > on_n:
            raise ValueError("load_off_n must not exceed load_on_n")
        self.on_n, self.off_n = on_n, off_n
        self.stance = False

    def update(self, fz: float) -> bool:
        if math.isfinite(fz):
            f = abs(fz)
            if self.stance and f < self.off_n:
                self.stance = False
            elif not self.stance and f > self.on_n:
                self.stance = True
        return self.stance


# ---------------------------------------------------------------- outputs

@dataclass
class Estimate:
    """What one step publishes: the pose, every Fig. 1 point, thigh angle and hip height."""

    t: float
    q: np.ndarray
    p: np.ndarray
    v: np.ndarray
    points: dict[str, np.ndarray]
    thigh_angle: float        # rad
    hip_height: float         # m
    cov_diag: np.ndarray
    stance: bool
    toe_active: bool
    lidar_used: bool
    knee: float               # rad, encoder value used
    ankle: float


COUNTERS = ("steps", "imu_rejected", "imu_saturated", "joints_rejected", "lidar_invalid", "lidar_rejected",
            "lidar_gated", "lidar_used", "accel_gated", "accel_skipped", "toe_gated", "toe_used", "anchors",
            "divergences", "reinits", "projection_qp_calls", "projection_qp_failures", "projection_unconverged",
            "projection_active_set", "projection_skipped")



class LegEKF:
    """Constrained EKF of the thigh IMU pose (paper section II-A).  Pure and deterministic."""

    def __init__(self, model: LegModel | None = None, params: EKFParams | None = None):
        self.model = model or LegModel()
        self.params = params or EKFParams()
        self.projector = Projector(unit_block=IQ, solver=self.params.projection_solver)
        self.counters: dict[str, int] = {k: 0 for k in COUNTERS}
        self.tilt = GravityTracker(1.0)    # issue 14: re-initialise from gravity, not from one sample
        self.x = np.zeros(N)
        self.Sigma = np.eye(N)
        self.initialized = False
        self.diverged = False
        self.why_diverged = ""
        self.stance = False
        self.stance_onset_t = -math.inf
        self.stance_end_t = -math.inf
        self.anchored_this_stance = False
        self.t = -math.inf
        self.knee = 0.0
        self.ankle = 0.0
        self._consec = {"accel": 0, "lidar": 0, "toe": 0}
        self.last: Estimate | None = None
        # The thigh's own acceleration makes the tilt error of eq. 8 correlated over ~accel_corr_time_s, not
        # white at 1 kHz: R is scaled by (τ / Δt) so a swing's worth of samples is not over-trusted.
        self._corr = math.sqrt(max(self.params.accel_corr_time_s, self.params.dt) / self.params.dt)
        # Buffers of the prediction (eqs. 2, 4): M = [F B] (10, 16) and blockdiag(Σ, σ_ω² I, σ_a² I) (16, 16).
        self._M = np.zeros((N, N + 6))
        self._M_dt = None
        self._M_scale = None
        self._Saug = np.zeros((N + 6, N + 6))
        self._Saug_sig = None
        # P = blockdiag(I − q qᵀ, I): the tangent-space projector of the update (see step)
        self._P = np.eye(N)
        R_TI = self.model.R_TI
        self._rti_identity = bool(np.array_equal(R_TI, np.eye(3)))

    # -- parameters
    def set_params(self, params: EKFParams) -> None:
        """Live tuning: takes effect at the next step."""
        self.params = params
        self.projector.solver = params.projection_solver
        self._corr = math.sqrt(max(params.accel_corr_time_s, params.dt) / params.dt)

    # -- initialisation
    def _tilt_quat(self, accel) -> np.ndarray:
        """Orientation with the thigh's zero yaw whose up direction matches the accelerometer."""
        accel = np.asarray(accel, float)
        n = float(np.linalg.norm(accel))
        if not math.isfinite(n) or n < 1e-3:
            return rot_to_quat(self.model.R_TI)       # thigh upright
        u = self.model.R_TI @ (accel / n)           # world up in thigh coordinates
        roll = math.atan2(u[1], u[2])
        pitch = math.atan2(-u[0], math.hypot(u[1], u[2]))
        R_thigh = rpy_matrix((math.degrees(roll), math.degrees(pitch), 0.0))
        return rot_to_quat(R_thigh @ self.model.R_TI)

    def reset(self, accel=None, knee: float | None = None, ankle: float | None = None,
              q=None, p=None, v=None) -> None:
        """(Re-)initialise: tilt from the accelerometer (or ``q``), zero yaw, the toe at the origin
        (or ``p``), v = 0 (or ``v``)."""
        if knee is not None:
            self.knee = float(knee)
        if ankle is not None:
            self.ankle = float(ankle)
        if q is None:
            q = self._tilt_quat(accel) if accel is not None else rot_to_quat(self.model.R_TI)
        q = np.asarray(q, float) / np.linalg.norm(q)
        x = np.zeros(N)
        x[IQ] = q
        if p is None:
            c_toe = self.model.imu_frame_points_fast(self.knee, self.ankle)["toe"]
            p = -quat_to_rot(q) @ np.asarray(c_toe)
        x[IP] = p
        if v is not None:
            x[IV] = v
        self.x = x
        pr = self.params
        # Orientation std along the tangent of the unit sphere (half-angle), a little along q so Σ stays PD.
        sq = 0.5 * pr.init_sigma_tilt
        Pq = sq * sq * (np.eye(4) - np.outer(q, q)) + _EPS_RADIAL * np.outer(q, q)
        S = np.zeros((N, N))
        S[IQ, IQ] = Pq
        S[IP, IP] = pr.init_sigma_pos ** 2 * np.eye(3)
        S[IV, IV] = pr.init_sigma_vel ** 2 * np.eye(3)
        self.Sigma = S
        self.initialized = True
        self.diverged = False
        self.why_diverged = ""
        for k in self._consec:
            self._consec[k] = 0

    def _diverge(self, why: str) -> None:
        if not self.diverged:
            self.counters["divergences"] += 1
        self.diverged = True
        self.why_diverged = why

    # -- constraints (eqs. 16–20)
    def _cons_values(self, xl: list, c_toe, c_heel, toe_xy: bool):
        """g (equalities eqs. 16–18 = 0, then inequalities eqs. 19–20 ≥ 0), a function returning ∂g/∂x as a
        flat row-major list (evaluated only if the projector needs it), and the number of equalities."""
        q = xl[0:4]
        w, a, b, c = q
        R = quat_to_rot9(q)
        tx = self.model.thigh_x_in_imu3
        r0, r1, _ = rot9_apply(R, tx)                              # thigh x axis in the world
        toe = rot9_apply(R, c_toe)
        pz = xl[6]
        g = [w * w + a * a + b * b + c * c - 1.0,                  # eq. 16
             math.atan2(r1, r0)]                                   # eq. 17, the thigh's yaw
        if toe_xy:                                                 # eq. 18
            g += (toe[0] + xl[4], toe[1] + xl[5])
        g += (toe[2] + pz, R[6] * c_heel[0] + R[7] * c_heel[1] + R[8] * c_heel[2] + pz)   # eqs. 19–20

        def jac() -> list:
            dr0, dr1, _ = drot_vec_dq_rows(q, tx)
            den = r0 * r0 + r1 * r1
            J = [2 * w, 2 * a, 2 * b, 2 * c, *_ZERO6,
                 (r0 * dr1[0] - r1 * dr0[0]) / den, (r0 * dr1[1] - r1 * dr0[1]) / den,
                 (r0 * dr1[2] - r1 * dr0[2]) / den, (r0 * dr1[3] - r1 * dr0[3]) / den, *_ZERO6]
            Jh = drot_vec_dq_z(q, c_heel)
            if toe_xy:
                Jt0, Jt1, Jt2 = drot_vec_dq_rows(q, c_toe)
                J += (*Jt0, *_P_ROWS[0], *Jt1, *_P_ROWS[1], *Jt2, *_P_ROWS[2], *Jh, *_P_ROWS[2])
            else:
                J += (*drot_vec_dq_z(q, c_toe), *_P_ROWS[2], *Jh, *_P_ROWS[2])
            return J

        return g, jac, (4 if toe_xy else 2)

    def constraints(self, c_toe, c_heel, toe_xy: bool):
        """cons(x) for :class:`Projector`: equalities eqs. 16–18 (= 0), then inequalities eqs. 19–20 (≥ 0);
        returns (g, J (n, 10) array, n_eq)."""
        def cons(x):
            g, jac, n_eq = self._cons_values(x.tolist(), c_toe, c_heel, toe_xy)
            return g, np.array(jac(), float).reshape(len(g), N), n_eq

        return cons

    def project(self, x: np.ndarray, Sigma: np.ndarray, c_toe, c_heel, toe_xy: bool) -> np.ndarray:
        """Eqs. 16–23 for this step's constraints.

        The quaternion is first normalised: with Σ q = ε q (kept by :meth:`step`) the radial move is
        exactly the Σ⁻¹-nearest point for eq. 16 alone, and it leaves the QP well conditioned (a radial
        residual would cost ~1/ε in the metric).  Eq. 16 stays in the QP, linearised, so the other
        corrections keep |q| = 1 to first order.  When the state then satisfies every constraint to the
        projector's tolerance the QP is skipped (counted in ``projection_skipped``).
        """
        xl = x.tolist()
        w, a, b, c = xl[0:4]
        s = _inv_norm(w * w + a * a + b * b + c * c)
        xl[0], xl[1], xl[2], xl[3] = w * s, a * s, b * s, c * s
        return self._project_unit(np.array(xl, float), Sigma, c_toe, c_heel, toe_xy)

    def _project_unit(self, x: np.ndarray, Sigma: np.ndarray, c_toe, c_heel, toe_xy: bool) -> np.ndarray:
        """:meth:`project` of an x whose quaternion is already normalised (what :meth:`step` passes)."""
        cv = self._cons_values

        def cons(xx):              # ∂g/∂x lazily, as a function returning a flat list (see Projector.project)
            return cv(xx.tolist(), c_toe, c_heel, toe_xy)

        return self.projector.project(x, Sigma, cons)

    # -- one 1 kHz sample
    def step(self, t: float, gyro, accel, knee: float, ankle: float, lidar_range: float | None,
             lidar_valid: bool, stance: bool, imu_saturated: bool = False) -> Estimate:
        """Predict with (gyro, accel), update, project; ``lidar_range`` None when the sample is missing."""
        pr = self.params
        C = self.counters
        C["steps"] += 1
        isfinite = math.isfinite

        # ---- input validation (before any update)
        try:
            g0, g1, g2 = map(float, gyro)
            a0, a1, a2 = map(float, accel)
            imu_ok = (isfinite(g0) and isfinite(g1) and isfinite(g2)
                      and isfinite(a0) and isfinite(a1) and isfinite(a2))
        except (TypeError, ValueError):
            imu_ok = False
        if not imu_ok:
            g0 = g1 = g2 = a0 = a1 = a2 = 0.0
        elif not imu_saturated:
            self.tilt.update((g0, g1, g2), (a0, a1, a2), pr.dt)
        try:
            knee, ankle = float(knee), float(ankle)
            joints_ok = isfinite(knee) and isfinite(ankle) and -0.6 < knee < 2.6 and -1.2 < ankle < 1.2
        except (TypeError, ValueError):
            joints_ok = False
        if joints_ok:
            self.knee, self.ankle = knee, ankle
        else:
            C["joints_rejected"] += 1                      # keep the last valid encoder values
        knee, ankle = self.knee, self.ankle
        c = self.model.imu_frame_points_fast(knee, ankle)
        c_toe = c["toe"]

        if not self.initialized:
            self.reset([a0, a1, a2] if imu_ok else None)

        # ---- stance timing and re-anchoring of the step frame
        if stance and not self.stance:
            # A "swing" shorter than min_swing_s is a load-cell dip within one stance (the foot rolling
            # onto the toe): the stance, its onset and its anchor carry on.
            if t - self.stance_end_t >= pr.min_swing_s:
                self.stance_onset_t = t
                self.anchored_this_stance = False
                if pr.impact_sigma_v > 0:
                    # Landing: the foot's impact changes the thigh's velocity faster than the IMU's
                    # bandwidth and range follow; say so, so the filter does not read it as tilt.
                    self.Sigma = self.Sigma.copy()
                    self.Sigma[IV, IV] += pr.impact_sigma_v ** 2 * np.eye(3)
        elif self.stance and not stance:
            self.stance_end_t = t
        self.stance = bool(stance)
        toe_active = self.stance and (t - self.stance_onset_t) >= pr.toe_delay_s - 1e-9
        if toe_active and not self.anchored_this_stance:
            self.anchored_this_stance = True
            # issue 14: the foot is flat 200 ms into stance, so the thigh pitch is knee − ankle.  Diverged, or (first
            # anchor) tilted more than 15° from that (a start from one accelerometer sample taken under acceleration):
            # start again from it (else from the tracked gravity).
            # Checked at the first anchor of a session only; later a divergence (300 gated LIDAR samples) decides.
            first, self.tilt.started = not self.tilt.started, True
            q_flat = foot_flat_quat(self.model, knee, ankle) if joints_ok and (first or self.diverged) else None
            if self.diverged or (first and pitch_error_deg(self.model, self.x[0:4], q_flat) > 15.0):
                C["reinits"] += 1
                if q_flat is not None:
                    self.reset(q=q_flat)
                else:
                    self.reset(self.tilt.accel() or ([a0, a1, a2] if imu_ok else None))
            else:
                self._anchor(c_toe)

        # ---- predict (eqs. 1–4)
        sat = bool(imu_saturated)
        grav = pr.gravity
        if imu_ok:
            gn = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
            an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            sat = sat or gn >= pr.gyro_range or an >= pr.accel_range
            if sat:
                C["imu_saturated"] += 1                    # clipped rates: trust the prediction less
                sg, sa = pr.sigma_gyro * 100.0, pr.sigma_accel * 100.0
            else:
                sg, sa = pr.sigma_gyro, pr.sigma_accel
        else:
            C["imu_rejected"] += 1
            # Coast: no rotation, gravity only, with a process noise that says we learnt nothing.
            gn, an = 0.0, grav
            sg, sa = 10.0 * pr.sigma_gyro + 0.5, 10.0 * pr.sigma_accel + 5.0
            R0 = quat_to_rot9(self.x[0:4].tolist())
            a0, a1, a2 = R0[6] * grav, R0[7] * grav, R0[8] * grav
        xl = self._predict((g0, g1, g2), (a0, a1, a2), pr.dt, grav)
        Sigma = self._predict_cov(sg, sa)

        xl, x, Sigma, lidar_used = stacked_update(self, xl, Sigma, imu_ok, sat, an, gn, (a0, a1, a2), lidar_range,
                                                  lidar_valid, toe_active, c_toe)
        # ---- constraint projection (eqs. 16–23)
        try:
            x = self._project_unit(x, Sigma, c_toe, c["heel"], toe_active)
        except (np.linalg.LinAlgError, ValueError):
            self._diverge("singular covariance in the projection")   # x keeps its unit q

        ps = self.projector.stats
        C["projection_qp_calls"] = ps.qp_calls
        C["projection_qp_failures"] = ps.qp_failures
        C["projection_unconverged"] = ps.unconverged
        C["projection_active_set"] = ps.active_set_solves
        C["projection_skipped"] = ps.skipped

        # ---- divergence checks
        xl = x.tolist()
        cov = Sigma.diagonal().copy()
        if not (isfinite(sum(xl)) and isfinite(_add_reduce(Sigma, None))):
            self._diverge("non-finite state")
            self.reset([a0, a1, a2] if imu_ok else None)   # NaN cannot be propagated; anchor again at stance
            x, Sigma = self.x, self.Sigma
            xl = x.tolist()
            cov = Sigma.diagonal().copy()
        else:
            pos_var = max(cov[4], cov[5], cov[6])
            if pos_var > pr.max_pos_std_m ** 2:
                self._diverge(f"position std {math.sqrt(pos_var):.2f} m")
            for k, n in self._consec.items():
                if n > pr.max_consecutive_rejections:
                    self._diverge(f"{k} innovations gated {n} times in a row")
        self.x, self.Sigma, self.t = x, Sigma, t

        est = self._estimate(t, c, toe_active, lidar_used, knee, ankle, xl, cov)
        self.last = est
        return est

    def _gate_all(self, S: list, ys: list, blocks: list) -> bool:
        """:func:`~services.estimation.update.gate_blocks` of this filter."""
        return gate_blocks(self, S, ys, blocks)

    _predict_values = staticmethod(predict_values)   # eq. 1 and [F B]: services/estimation/predict.py

    def _predict(self, gyro, accel, dt: float, g: float) -> list:
        """Eq. 1 from ``self.x``: returns f(x, u) as a list and fills the buffer ``_M`` = [F B] (eqs. 2, 4)."""
        xn, vals = self._predict_values(self.x.tolist(), gyro, accel, dt, g)
        M = self._M
        if self._M_dt != dt:
            M[:, 0:N] = np.eye(N)
            M[IP, IV] = dt * np.eye(3)
            self._M_scale = _m_scale(dt)
            self._M_dt = dt
        v = np.array(vals, float)
        v *= self._M_scale
        M.reshape(-1)[_M_IDX] = v
        return xn

    def _predict_cov(self, sg: float, sa: float) -> np.ndarray:
        """Eq. 4 with Q of eq. 2, Σ⁻ = F Σ Fᵀ + B diag(σ_ω² I, σ_a² I) Bᵀ, as one product
        [F B] blockdiag(Σ, σ_ω² I, σ_a² I) [F B]ᵀ of the buffers filled by :meth:`_predict`."""
        Sa = self._Saug
        if self._Saug_sig != (sg, sa):
            Sa[_SAUG_DIAG] = (sg * sg,) * 3 + (sa * sa,) * 3
            self._Saug_sig = (sg, sa)
        Sa[0:N, 0:N] = self.Sigma
        M = self._M
        return _dot(_dot(M, Sa), M.T)

    def _anchor(self, c_toe) -> None:
        """Re-anchor the step frame: the stance toe becomes the origin (x, y only; the ground stays z = 0)."""
        toe = rot9_apply(quat_to_rot9(self.x[0:4].tolist()), c_toe)
        self.x = self.x.copy()
        self.x[4] = -toe[0]
        self.x[5] = -toe[1]
        self.counters["anchors"] += 1

    def _estimate(self, t, c, toe_active, lidar_used, knee, ankle, xl=None, cov=None) -> Estimate:
        if xl is None:
            xl = self.x.tolist()
        if cov is None:
            cov = self.Sigma.diagonal().copy()
        R = quat_to_rot9(xl[0:4])
        m = self.model
        pts = m.world_points_fast(R, xl[4:7], c)
        x = self.x.copy()                                  # one copy; q, p, v are views of it
        return Estimate(t=t, q=x[0:4], p=x[4:7], v=x[7:10], points=pts,
                        thigh_angle=m.thigh_angle_fast(R), hip_height=pts["hip"][2],
                        cov_diag=cov, stance=self.stance, toe_active=toe_active,
                        lidar_used=lidar_used, knee=knee, ankle=ankle)


_SAUG_DIAG = (np.arange(N, N + 6), np.arange(N, N + 6))
_add_reduce = np.add.reduce
_dot = np.dot
