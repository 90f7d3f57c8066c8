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

The per-step kinematics use :mod:`services.estimation.fastkin`, a scalar
evaluation of the leg model's own formulas (tested equal to it), because the
vectorised leg-model calls alone would exceed the 150 µs budget.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from services.common.leg_model import (LegModel, LegParams, drot_vec_dq, quat_to_rot, rot_to_quat,
                                       rpy_matrix, thigh_angle_from_rot)
from services.estimation import fastkin as fk
from services.estimation.projection import Projector, spd_solve

G = 9.81
N = 10
IQ, IP, IV = slice(0, 4), slice(4, 7), slice(7, 10)
E_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class EKFParams:
    """Tuning of :class:`LegEKF`, SI units and radians (see ``services/estimation/params.py``)."""

    sigma_gyro: float = 0.054
    sigma_accel: float = 0.15
    sigma_lidar: float = 0.0054
    sigma_foot: float = 0.001
    accel_dyn_gain: float = 2.0
    accel_gyro_gain: float = 1.0
    accel_corr_time_s: float = 0.05
    use_lidar: bool = True
    lidar_min_m: float = 0.05
    lidar_max_m: float = 3.0
    gyro_range: float = math.radians(2000.0)
    accel_range: float = 156.9
    toe_delay_s: float = 0.2
    min_swing_s: float = 0.1
    projection_solver: str = "kkt"
    impact_sigma_v: float = 0.5
    gate_accel: float = 21.1
    gate_lidar: float = 15.1
    gate_toe: float = 60.0
    max_pos_std_m: float = 1.0
    max_consecutive_rejections: int = 300
    init_sigma_tilt: float = math.radians(5.0)
    init_sigma_pos: float = 0.05
    init_sigma_vel: float = 0.2
    dt: float = 1e-3
    gravity: float = G

    @classmethod
    def from_config(cls, cfg: Mapping[str, object]) -> "EKFParams":
        c = cfg
        return cls(
            sigma_gyro=float(c["ekf.sigma_gyro_rps"]), sigma_accel=float(c["ekf.sigma_accel_mps2"]),
            sigma_lidar=float(c["ekf.sigma_lidar_m"]), sigma_foot=float(c["ekf.sigma_foot_m"]),
            accel_dyn_gain=float(c["ekf.accel_dyn_gain"]), accel_gyro_gain=float(c["ekf.accel_gyro_gain"]),
            accel_corr_time_s=float(c["ekf.accel_corr_time_s"]),
            use_lidar=bool(c["ekf.use_lidar"]), lidar_min_m=float(c["ekf.lidar_min_m"]),
            lidar_max_m=float(c["ekf.lidar_max_m"]), gyro_range=math.radians(float(c["ekf.gyro_range_dps"])),
            accel_range=float(c["ekf.accel_range_mps2"]), toe_delay_s=float(c["ekf.toe_delay_s"]),
            min_swing_s=float(c["ekf.min_swing_s"]), projection_solver=str(c["ekf.projection_solver"]),
            impact_sigma_v=float(c["ekf.impact_sigma_v_mps"]),
            gate_accel=float(c["ekf.gate_accel"]), gate_lidar=float(c["ekf.gate_lidar"]),
            gate_toe=float(c["ekf.gate_toe"]), max_pos_std_m=float(c["ekf.max_pos_std_m"]),
            max_consecutive_rejections=int(c["ekf.max_consecutive_rejections"]),
            init_sigma_tilt=math.radians(float(c["ekf.init_sigma_tilt_deg"])),
            init_sigma_pos=float(c["ekf.init_sigma_pos_m"]), init_sigma_vel=float(c["ekf.init_sigma_vel_mps"]))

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


# ---------------------------------------------------------------- quaternion algebra for f_gyro

def quat_exp(phi) -> tuple[float, float, float, float]:
    """exp of the pure quaternion (0, φ): (cos‖φ‖, sin‖φ‖ φ/‖φ‖)."""
    th = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    s = math.sin(th) / th if th > 1e-8 else 1.0 - th * th / 6.0
    return (math.cos(th), s * phi[0], s * phi[1], s * phi[2])


def quat_exp_jacobian(phi) -> np.ndarray:
    """∂ exp(φ) / ∂φ, shape (4, 3)."""
    p0, p1, p2 = phi
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    th = math.sqrt(th2)
    if th > 1e-4:
        s = math.sin(th) / th
        c2 = (math.cos(th) - s) / th2
    else:  # series: sin θ/θ ≈ 1 − θ²/6, (cos θ − sin θ/θ)/θ² ≈ −1/3 + θ²/30
        s = 1.0 - th2 / 6.0
        c2 = -1.0 / 3.0 + th2 / 30.0
    return np.array([[-s * p0, -s * p1, -s * p2],
                     [s + c2 * p0 * p0, c2 * p0 * p1, c2 * p0 * p2],
                     [c2 * p1 * p0, s + c2 * p1 * p1, c2 * p1 * p2],
                     [c2 * p2 * p0, c2 * p2 * p1, s + c2 * p2 * p2]])


def quat_left(q) -> list:
    """M_L(q): q ⊗ r = M_L(q) r (Hamilton product, matches ``quat_to_rot``)."""
    w, x, y, z = q
    return [[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]


def quat_right(r) -> list:
    """M_R(r): q ⊗ r = M_R(r) q."""
    w, x, y, z = r
    return [[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]]


# ---------------------------------------------------------------- the dynamics (eq. 1)

def dynamics(x, gyro, accel, dt: float, g: float = G):
    """f(x, u) of eq. 1 and its Jacobians F = ∂f/∂x (10, 10) and B = ∂f/∂u (10, 6).

    f_gyro is q ⊗ exp(ω Δt / 2), the exact integral of a constant body rate;
    position and velocity use R_OI(q_{t−1}) as eq. 1 does.
    """
    xl = x.tolist() if isinstance(x, np.ndarray) else list(x)
    q = xl[0:4]
    phi = (0.5 * dt * gyro[0], 0.5 * dt * gyro[1], 0.5 * dt * gyro[2])
    dq = quat_exp(phi)
    MR = quat_right(dq)
    R = fk.rot(q)
    aw = fk.matvec(R, accel)
    aw = (aw[0], aw[1], aw[2] - g)
    hdt2 = 0.5 * dt * dt
    xn = np.empty(N)
    xn[0:4] = [MR[i][0] * q[0] + MR[i][1] * q[1] + MR[i][2] * q[2] + MR[i][3] * q[3] for i in range(4)]
    xn[4:7] = [xl[4 + i] + dt * xl[7 + i] + hdt2 * aw[i] for i in range(3)]
    xn[7:10] = [xl[7 + i] + dt * aw[i] for i in range(3)]
    F = _EYE10.copy()
    F[IQ, IQ] = MR
    dRa = np.array(fk.drot(q, accel))               # ∂(R(q) a)/∂q
    F[IP, IQ] = hdt2 * dRa
    F[IV, IQ] = dt * dRa
    F[IP, IV] = _DT_EYE3 if dt == 1e-3 else dt * np.eye(3)
    B = np.zeros((N, 6))
    B[IQ, 0:3] = (np.array(quat_left(q)) @ quat_exp_jacobian(phi)) * (0.5 * dt)
    Rm = np.array(R).reshape(3, 3)
    B[IP, 3:6] = hdt2 * Rm
    B[IV, 3:6] = dt * Rm
    return xn, F, B


_EYE10 = np.eye(N)
_DT_EYE3 = 1e-3 * np.eye(3)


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
            "divergences", "reinits", "projection_qp_calls", "projection_qp_failures", "projection_unconverged", "projection_active_set")


class LegEKF:
    """Constrained EKF of the thigh IMU pose (paper section II-A).  Pure and deterministic."""

    def __init__(self, model: LegModel | None = None, params: EKFParams | None = None):
        self.model = model or LegModel()
        self.fast = fk.FastLeg(self.model)
        self.params = params or EKFParams()
        self.projector = Projector(unit_block=IQ, solver=self.params.projection_solver)
        self.counters: dict[str, int] = {k: 0 for k in COUNTERS}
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
        self._F = np.eye(N)
        self._F_dt = None
        # The thigh's own acceleration makes the tilt error of eq. 8 correlated over ~accel_corr_time_s, not
        # white at 1 kHz: R is scaled by (τ / Δt) so a swing's worth of samples is not over-trusted.
        self._corr = math.sqrt(max(self.params.accel_corr_time_s, self.params.dt) / self.params.dt)
        # eq. 2, accelerometer part: [½Δt² R; Δt R] σ_a² [·]ᵀ with R Rᵀ = I (unit q after every projection)
        self._set_qpv(self.params.dt)

    def _set_qpv(self, dt: float) -> None:
        k = np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
        self._Qpv = np.kron(k, np.eye(3))
        self._Qpv_dt = dt

    # -- parameters
    def set_params(self, params: EKFParams) -> None:
        """Live tuning: takes effect at the next step."""
        self.params = params
        self.projector.solver = params.projection_solver
        self._corr = math.sqrt(max(params.accel_corr_time_s, params.dt) / params.dt)
        if params.dt != self._Qpv_dt:
            self._set_qpv(params.dt)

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
            c_toe = self.fast.points(self.knee, self.ankle)["toe"]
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
    def constraints(self, c_toe, c_heel, toe_xy: bool):
        """cons(x) for :class:`Projector`: equalities eqs. 16–18 (= 0), then inequalities eqs. 19–20 (≥ 0)."""
        cx = self.fast.thigh_x
        n_eq = 4 if toe_xy else 2
        z6 = _ZERO6

        def cons(x):
            xl = x.tolist()
            q = xl[0:4]
            R = fk.rot(q)
            r0, r1, _ = fk.matvec(R, cx)                   # thigh x axis in the world
            dr = fk.drot(q, cx)
            den = r0 * r0 + r1 * r1
            toe = fk.matvec(R, c_toe)
            Jt = fk.drot(q, c_toe)
            g = [q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3] - 1.0,   # eq. 16
                 math.atan2(r1, r0)]                                          # eq. 17, the thigh's yaw
            J = [[2 * q[0], 2 * q[1], 2 * q[2], 2 * q[3]] + z6,
                 [(r0 * dr[1][i] - r1 * dr[0][i]) / den for i in range(4)] + z6]
            if toe_xy:                                                        # eq. 18
                g += [toe[0] + xl[4], toe[1] + xl[5]]
                J += [Jt[0] + _UNIT_P[0], Jt[1] + _UNIT_P[1]]
            g += [toe[2] + xl[6], R[6] * c_heel[0] + R[7] * c_heel[1] + R[8] * c_heel[2] + xl[6]]   # eqs. 19–20
            J += [Jt[2] + _UNIT_P[2], fk.drot(q, c_heel)[2] + _UNIT_P[2]]
            return g, np.array(J), n_eq

        return cons

    def project(self, x: np.ndarray, Sigma: np.ndarray, c_toe, c_heel, toe_xy: bool) -> np.ndarray:
        """Eqs. 16–23 for this step's constraints.

        The quaternion is first normalised: with Σ q = ε q (kept by :meth:`step`) the radial move is
        exactly the Σ⁻¹-nearest point for eq. 16 alone, and it leaves the QP well conditioned (a radial
        residual would cost ~1/ε in the metric).  Eq. 16 stays in the QP, linearised, so the other
        corrections keep |q| = 1 to first order.
        """
        x = x.copy()
        x[IQ] /= math.sqrt(float(x[IQ] @ x[IQ]))
        return self.projector.project(x, Sigma, self.constraints(c_toe, c_heel, toe_xy))

    # -- one 1 kHz sample
    def step(self, t: float, gyro, accel, knee: float, ankle: float, lidar_range: float | None,
             lidar_valid: bool, stance: bool, imu_saturated: bool = False) -> Estimate:
        """Predict with (gyro, accel), update, project; ``lidar_range`` None when the sample is missing."""
        pr = self.params
        C = self.counters
        C["steps"] += 1

        # ---- input validation (before any update)
        try:
            g3 = [float(v) for v in gyro]
            a3 = [float(v) for v in accel]
            imu_ok = len(g3) == 3 and len(a3) == 3 and all(map(math.isfinite, g3 + a3))
        except (TypeError, ValueError):
            imu_ok = False
        if not imu_ok:
            g3 = a3 = [0.0, 0.0, 0.0]
        try:
            knee, ankle = float(knee), float(ankle)
            joints_ok = math.isfinite(knee) and math.isfinite(ankle) and -0.6 < knee < 2.6 and -1.2 < ankle < 1.2
        except (TypeError, ValueError):
            joints_ok = False
        if joints_ok:
            self.knee, self.ankle = knee, ankle
        else:
            C["joints_rejected"] += 1                      # keep the last valid encoder values
        knee, ankle = self.knee, self.ankle
        c = self.fast.points(knee, ankle)

        if not self.initialized:
            self.reset(a3 if imu_ok else None)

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
            if self.diverged:
                C["reinits"] += 1
                self.reset(a3 if imu_ok else None)
            else:
                self._anchor(c["toe"])

        # ---- predict (eqs. 1–4)
        sat = bool(imu_saturated)
        if imu_ok:
            gn = math.sqrt(g3[0] * g3[0] + g3[1] * g3[1] + g3[2] * g3[2])
            an = math.sqrt(a3[0] * a3[0] + a3[1] * a3[1] + a3[2] * a3[2])
            sat = sat or gn >= pr.gyro_range or an >= pr.accel_range
            if sat:
                C["imu_saturated"] += 1                    # clipped rates: trust the prediction less
            sg = pr.sigma_gyro * (100.0 if sat else 1.0)
            sa = pr.sigma_accel * (100.0 if sat else 1.0)
        else:
            C["imu_rejected"] += 1
            # Coast: no rotation, gravity only, with a process noise that says we learnt nothing.
            gn, an = 0.0, pr.gravity
            sg, sa = 10.0 * pr.sigma_gyro + 0.5, 10.0 * pr.sigma_accel + 5.0
            R0 = fk.rot(self.x[0:4].tolist())
            a3 = [R0[6] * pr.gravity, R0[7] * pr.gravity, R0[8] * pr.gravity]
        x, F, Bq = self._predict(g3, a3, pr.dt, pr.gravity)
        Sigma = F @ self.Sigma @ F.T                        # eq. 4
        Sigma[IQ, IQ] += (sg * sg) * (Bq @ Bq.T)            # eq. 2: gyro part ∂f/∂ω σ_ω² ∂f/∂ωᵀ
        Sigma[4:10, 4:10] += (sa * sa) * self._Qpv          # eq. 2: accelerometer part (R Rᵀ = I)

        # ---- updates (eqs. 5–15), stacked; each block gated on its own first
        xl = x.tolist()
        q = xl[0:4]
        R = fk.rot(q)
        Hs, ys, rs, blocks = [], [], [], []

        if imu_ok and not sat and an > 0.2 * pr.gravity:
            # eq. 8: normalised accelerometer against the third row of R_OI, expressed in thigh axes
            # (R_TI z vs R_TI h, a constant rotation) so that R can be diagonal there: the thigh's own
            # acceleration (swing about the hip, stance about the ankle) lies in its sagittal x–z plane,
            # so only those two axes get the dynamic inflation; the lateral axis keeps σ_a/g.
            # The sensor noise is white (σ_a/g per sample); the dynamic part is correlated over
            # accel_corr_time_s, hence its √(τ/Δt) scaling.
            s_lat = pr.sigma_accel / pr.gravity
            s_dyn = (pr.accel_dyn_gain * abs(an - pr.gravity) + pr.accel_gyro_gain * gn) / pr.gravity * self._corr
            s_sag = math.sqrt(s_lat * s_lat + s_dyn * s_dyn)
            Jg = fk.gravity_jac(q)
            e = (a3[0] / an - R[6], a3[1] / an - R[7], a3[2] / an - R[8])
            T = self.fast.RTI
            H1 = [[T[3 * i] * Jg[0][j] + T[3 * i + 1] * Jg[1][j] + T[3 * i + 2] * Jg[2][j] for j in range(4)]
                  + _ZERO6 for i in range(3)]
            y1 = list(fk.matvec(T, e))
            self._add("accel", H1, y1, [s_sag * s_sag, s_lat * s_lat, s_sag * s_sag], pr.gate_accel,
                      Hs, ys, rs, blocks)
        else:
            C["accel_skipped"] += 1

        lidar_ok = False
        if pr.use_lidar and lidar_range is not None:
            try:
                lr = float(lidar_range)
            except (TypeError, ValueError):
                lr = math.nan
            if not lidar_valid:
                C["lidar_invalid"] += 1                    # dropout: skip this update
            elif not (math.isfinite(lr) and pr.lidar_min_m <= lr <= pr.lidar_max_m):
                C["lidar_rejected"] += 1
            else:
                ell, dq_, dpz = self.fast.lidar(q, R, xl[6])   # eq. 10
                if math.isfinite(ell):
                    H2 = [dq_ + [0.0, 0.0, dpz, 0.0, 0.0, 0.0]]
                    lidar_ok = True
                    self._add("lidar", H2, [lr - ell], pr.sigma_lidar ** 2, pr.gate_lidar, Hs, ys, rs, blocks)
                else:
                    C["lidar_rejected"] += 1

        if toe_active:
            ct = c["toe"]                                  # eq. 12: toe at the origin, z3 = 0
            toe = fk.matvec(R, ct)
            Jt = fk.drot(q, ct)
            H3 = [Jt[i] + _UNIT_P[i] for i in range(3)]
            y3 = [-(toe[i] + xl[4 + i]) for i in range(3)]
            self._add("toe", H3, y3, pr.sigma_foot ** 2, pr.gate_toe, Hs, ys, rs, blocks)

        if Hs:
            H = np.array(Hs)
            PHt = Sigma @ H.T
            S = H @ PHt
            S[_diag(len(rs))] += rs
            if not self._gate_all(S, ys, blocks):
                keep = [i for b in blocks if b[3] for i in range(b[1], b[1] + b[2])]
                H, PHt, S = H[keep], PHt[:, keep], S[np.ix_(keep, keep)]
                ys = [ys[i] for i in keep]
                rs = [rs[i] for i in keep]
        # Σ is kept on the tangent space of the unit quaternion, P = I − q qᵀ (q block).  The homogeneous
        # R(q) of the leg model makes every Jacobian partly radial (∂(R c)/∂q · q = 2 R c), so p and v pick
        # up correlations with the radial direction, whose variance is ~0; the Σ⁻¹-metric projection of
        # eq. 16 would then "fix" |q| = 1 by moving p, v and the tilt.  With Σ q = ε q it is the plain
        # radial normalisation.  P is folded into the Joseph form: P(I − KH) Σ (·)ᵀ + PK R (PK)ᵀ.
        K = None
        if Hs and ys:
            r = np.array(rs)
            try:
                K = spd_solve(S, PHt.T).T                  # eq. 5
            except (np.linalg.LinAlgError, ValueError):
                self._diverge("innovation covariance not positive definite")
        if K is not None:
            x = x + K @ np.array(ys)                       # eq. 6
        qv = x[IQ] / math.sqrt(float(x[IQ] @ x[IQ]))
        qq = np.outer(qv, qv)
        if K is not None:
            K[0:4] -= np.outer(qv, qv @ K[0:4])
            A = _EYE10 - K @ H
            A[IQ, IQ] -= qq
            Sigma = A @ Sigma @ A.T + (K * r) @ K.T        # eq. 7, Joseph form (with P)
        else:
            A = _EYE10.copy()
            A[IQ, IQ] -= qq
            Sigma = A @ Sigma @ A
        Sigma[IQ, IQ] += _EPS_RADIAL * qq
        Sigma = 0.5 * (Sigma + Sigma.T)
        lidar_used = lidar_ok and all(b[3] for b in blocks if b[0] == "lidar")
        if lidar_used:
            C["lidar_used"] += 1
        if toe_active and any(b[3] for b in blocks if b[0] == "toe"):
            C["toe_used"] += 1

        # ---- constraint projection (eqs. 16–23)
        try:
            x = self.project(x, Sigma, c["toe"], c["heel"], toe_active)
        except (np.linalg.LinAlgError, ValueError):
            self._diverge("singular covariance in the projection")
            x = x.copy()
            x[IQ] /= np.linalg.norm(x[IQ])

        ps = self.projector.stats
        C["projection_qp_calls"] = ps.qp_calls
        C["projection_qp_failures"] = ps.qp_failures
        C["projection_unconverged"] = ps.unconverged
        C["projection_active_set"] = ps.active_set_solves

        # ---- divergence checks
        if not (math.isfinite(float(x.sum())) and math.isfinite(float(Sigma.sum()))):
            self._diverge("non-finite state")
            self.reset(a3 if imu_ok else None)             # NaN cannot be propagated; anchor again at stance
            x, Sigma = self.x, self.Sigma
        else:
            pos_var = max(Sigma[4, 4], Sigma[5, 5], Sigma[6, 6])
            if pos_var > pr.max_pos_std_m ** 2:
                self._diverge(f"position std {math.sqrt(pos_var):.2f} m")
            for k, n in self._consec.items():
                if n > pr.max_consecutive_rejections:
                    self._diverge(f"{k} innovations gated {n} times in a row")
        self.x, self.Sigma, self.t = x, Sigma, t

        est = self._estimate(t, c, toe_active, lidar_used, knee, ankle)
        self.last = est
        return est

    def _add(self, name, H, y, r, gate, Hs, ys, rs, blocks) -> None:
        """Stack one observation block; [name, first row, rows, accepted, gate]."""
        blocks.append([name, len(ys), len(y), True, gate])
        Hs.extend(H)
        ys.extend(y)
        rs.extend(r if isinstance(r, list) else [r] * len(y))

    def _gate_all(self, S: np.ndarray, ys: list, blocks: list) -> bool:
        """Mahalanobis gate of each block, d² = yᵀ (H Σ Hᵀ + R)⁻¹ y ≤ gate (the diagonal block of S).

        Marks rejected blocks and counts them; True when every block passed.
        """
        Sl = S.tolist()
        ok = True
        for b in blocks:
            name, i0, n, _, gate = b
            blk = [row[i0:i0 + n] for row in Sl[i0:i0 + n]]
            d2 = _mahalanobis(blk, ys[i0:i0 + n])
            if d2 <= gate:                                 # NaN fails too
                self._consec[name] = 0
            else:
                b[3] = ok = False
                self.counters[name + "_gated"] += 1
                self._consec[name] += 1
        return ok

    def _predict(self, gyro, accel, dt: float, g: float):
        """f(x, u) of eq. 1, F = ∂f/∂x, and ∂f_q/∂ω (4, 3) — the cheap form of :func:`dynamics`."""
        xl = self.x.tolist()
        q = xl[0:4]
        phi = (0.5 * dt * gyro[0], 0.5 * dt * gyro[1], 0.5 * dt * gyro[2])
        dq = quat_exp(phi)
        MR = quat_right(dq)
        R = fk.rot(q)
        aw = fk.matvec(R, accel)
        aw = (aw[0], aw[1], aw[2] - g)
        hdt2 = 0.5 * dt * dt
        xn = np.array([MR[i][0] * q[0] + MR[i][1] * q[1] + MR[i][2] * q[2] + MR[i][3] * q[3] for i in range(4)]
                      + [xl[4 + i] + dt * xl[7 + i] + hdt2 * aw[i] for i in range(3)]
                      + [xl[7 + i] + dt * aw[i] for i in range(3)])
        F = self._F
        if self._F_dt != dt:
            F[IP, IV] = dt * np.eye(3)
            self._F_dt = dt
        dRa = fk.drot(q, accel)
        F[0:4, 0:4] = MR
        F[4:10, 0:4] = [[hdt2 * v for v in row] for row in dRa] + [[dt * v for v in row] for row in dRa]
        Bq = np.array(quat_left(q)) @ quat_exp_jacobian(phi)
        Bq *= 0.5 * dt
        return xn, F, Bq

    def _anchor(self, c_toe) -> None:
        """Re-anchor the step frame: the stance toe becomes the origin (x, y only; the ground stays z = 0)."""
        toe = fk.matvec(fk.rot(self.x[0:4].tolist()), c_toe)
        self.x = self.x.copy()
        self.x[4] = -toe[0]
        self.x[5] = -toe[1]
        self.counters["anchors"] += 1

    def _estimate(self, t, c, toe_active, lidar_used, knee, ankle) -> Estimate:
        xl = self.x.tolist()
        q, p = xl[0:4], xl[4:7]
        R = fk.rot(q)
        pts = {}
        for k, ck in list(c.items()) + [("hip", self.fast.hip), ("lidar", self.fast.lid)]:
            w = fk.matvec(R, ck)
            pts[k] = (p[0] + w[0], p[1] + w[1], p[2] + w[2])
        pts["imu"] = tuple(p)
        # thigh angle of leg_model.thigh_angle_from_rot: femur = −(thigh z axis) = −R R_TIᵀ e_z
        fz = self.fast.femur
        f = fk.matvec(R, fz)
        return Estimate(t=t, q=self.x[IQ].copy(), p=self.x[IP].copy(), v=self.x[IV].copy(), points=pts,
                        thigh_angle=math.atan2(f[0], -f[2]), hip_height=pts["hip"][2],
                        cov_diag=self.Sigma.diagonal().copy(), stance=self.stance, toe_active=toe_active,
                        lidar_used=lidar_used, knee=knee, ankle=ankle)


_ZERO6 = [0.0] * 6
_EPS_RADIAL = 1e-12          # variance kept along q itself so Σ stays positive definite
_UNIT_P = ([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
_DIAG = {n: np.diag_indices(n) for n in range(1, 11)}


def _diag(n: int):
    return _DIAG[n]


def _mahalanobis(S: list, y: list) -> float:
    """yᵀ S⁻¹ y for a 1×1 or 3×3 SPD S, in closed form (numpy's solve costs more than the rest)."""
    if len(y) == 1:
        return y[0] * y[0] / S[0][0]
    (a, b, c), (d, e, f), (g, h, i) = S
    A, B, Cc = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * Cc
    inv = ((A, -(b * i - c * h), b * f - c * e),
           (B, a * i - c * g, -(a * f - c * d)),
           (Cc, -(a * h - b * g), a * e - b * d))
    y0, y1, y2 = y
    return (y0 * (inv[0][0] * y0 + inv[0][1] * y1 + inv[0][2] * y2)
            + y1 * (inv[1][0] * y0 + inv[1][1] * y1 + inv[1][2] * y2)
            + y2 * (inv[2][0] * y0 + inv[2][1] * y1 + inv[2][2] * y2)) / det
