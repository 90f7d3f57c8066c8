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
from services.common.leg_model import (LegModel, LegParams, drot_vec_dq_rows, drot_vec_dq_z, gravity_direction_rows,
                                       quat_to_rot, quat_to_rot9, rot9_apply, rot_to_quat, rpy_matrix)
from services.estimation.tilt import GravityTracker, foot_flat_quat, pitch_error_deg
from services.estimation.projection import Projector, spd_solve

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

def _quat_step(q, phi):
    """q ⊗ exp(φ); M_R(exp φ) = ∂(q ⊗ exp φ)/∂q as a row-major 16-tuple; ∂(q ⊗ exp φ)/∂φ as its 3 columns."""
    w, a, b, c = q
    p0, p1, p2 = phi
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    th = math.sqrt(th2)
    d0 = math.cos(th)
    s = math.sin(th) / th if th > 1e-8 else 1.0 - th2 / 6.0
    d1, d2, d3 = s * p0, s * p1, s * p2
    qn = (w * d0 - a * d1 - b * d2 - c * d3, w * d1 + a * d0 + b * d3 - c * d2,
          w * d2 - a * d3 + b * d0 + c * d1, w * d3 + a * d2 - b * d1 + c * d0)
    MR = (d0, -d1, -d2, -d3, d1, d0, d3, -d2, d2, -d3, d0, d1, d3, d2, -d1, d0)
    # ∂ exp(φ)/∂φ (as quat_exp_jacobian), then M_L(q) times it: the columns are q ⊗ (∂exp/∂φ_j)
    if th > 1e-4:
        sj = s
        c2 = (d0 - s) / th2
    else:  # series: sin θ/θ ≈ 1 − θ²/6, (cos θ − sin θ/θ)/θ² ≈ −1/3 + θ²/30
        sj = 1.0 - th2 / 6.0
        c2 = -1.0 / 3.0 + th2 / 30.0
    # column j of ∂exp/∂φ is (−s_j φ_j, c₂ φ φ_j + s_j e_j); the columns of ∂(q ⊗ exp φ)/∂φ are q ⊗ that
    cols = []
    for e0, e1, e2, e3 in ((-sj * p0, c2 * p0 * p0 + sj, c2 * p1 * p0, c2 * p2 * p0),
                           (-sj * p1, c2 * p0 * p1, c2 * p1 * p1 + sj, c2 * p2 * p1),
                           (-sj * p2, c2 * p0 * p2, c2 * p1 * p2, c2 * p2 * p2 + sj)):
        cols.append((w * e0 - a * e1 - b * e2 - c * e3, a * e0 + w * e1 - c * e2 + b * e3,
                     b * e0 + c * e1 + w * e2 - a * e3, c * e0 - b * e1 + a * e2 + w * e3))
    return qn, MR, cols


def dynamics(x, gyro, accel, dt: float, g: float = G):
    """f(x, u) of eq. 1 and its Jacobians F = ∂f/∂x (10, 10) and B = ∂f/∂u (10, 6).

    f_gyro is q ⊗ exp(ω Δt / 2), the exact integral of a constant body rate;
    position and velocity use R_OI(q_{t−1}) as eq. 1 does.  (The reference form of
    :meth:`LegEKF._predict`, which fills the same F and B into its buffer.)
    """
    xl = x.tolist() if isinstance(x, np.ndarray) else [float(v) for v in x]
    xn, vals = LegEKF._predict_values(xl, [float(v) for v in gyro], [float(v) for v in accel], dt, g)
    F = np.eye(N)
    B = np.zeros((N, 6))
    full = np.zeros((N, N + 6))
    full.reshape(-1)[_M_IDX] = np.multiply(vals, _m_scale(dt))
    F[:, 0:4] = full[:, 0:4]
    F[IP, IV] = dt * np.eye(3)
    B[:] = full[:, N:]
    return np.array(xn), F, B


@dataclass(frozen=True)
class _Block:
    """One block of the prediction's [F B] (10 × 16) that depends on (x, u) (eqs. 1, 4)."""

    name: str
    rows: slice
    cols: slice            # columns of [F B]: 0–9 the state, 10–12 ω, 13–15 a
    factor: str            # "1", "dt", "dt/2" or "dt²/2": the power of Δt it is scaled by
    by_columns: bool = False   # its values are listed column by column

    def index(self) -> list[int]:
        W = N + 6
        r, c = range(self.rows.start, self.rows.stop), range(self.cols.start, self.cols.stop)
        if self.by_columns:
            return [i * W + j for j in c for i in r]
        return [i * W + j for i in r for j in c]


# The blocks, in the order :meth:`LegEKF._predict_values` lists their values (one table, so the
# indices, the factors and the values cannot drift apart).
_FB_BLOCKS = (
    _Block("∂q/∂q = M_R(exp φ)", IQ, slice(0, 4), "1"),
    _Block("∂p/∂q = ½Δt² ∂(R a)/∂q", IP, slice(0, 4), "dt²/2"),
    _Block("∂v/∂q = Δt ∂(R a)/∂q", IV, slice(0, 4), "dt"),
    _Block("∂q/∂ω = ½Δt ∂(q ⊗ exp φ)/∂φ", IQ, slice(N, N + 3), "dt/2", by_columns=True),
    _Block("∂p/∂a = ½Δt² R", IP, slice(N + 3, N + 6), "dt²/2"),
    _Block("∂v/∂a = Δt R", IV, slice(N + 3, N + 6), "dt"),
)


def _m_index() -> np.ndarray:
    """Flat indices into the (10, 16) buffer [F B] of the entries :meth:`LegEKF._predict_values` fills."""
    return np.array([i for blk in _FB_BLOCKS for i in blk.index()], dtype=np.intp)


def _m_scale(dt: float) -> np.ndarray:
    """The factor of each of those entries (1, ½Δt², Δt, Δt/2 by block)."""
    f = {"1": 1.0, "dt": dt, "dt/2": 0.5 * dt, "dt²/2": 0.5 * dt * dt}
    return np.array([f[blk.factor] for blk in _FB_BLOCKS
                     for _ in range((blk.rows.stop - blk.rows.start) * (blk.cols.stop - blk.cols.start))])


_M_IDX = _m_index()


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

_ZERO6 = [0.0] * 6
_EPS_RADIAL = 1e-12          # variance kept along q itself so Σ stays positive definite
_P_ROWS = ([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
_QQ_IDX = np.array([i * N + j for i in range(4) for j in range(4)], dtype=np.intp)   # the q block of a (10, 10)
_DIAG = {n: np.arange(0, n * n, n + 1) for n in range(1, N + 1)}                    # flat diagonal of an (n, n)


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

        # ---- updates (eqs. 5–15), stacked; each block gated on its own first
        q = xl[0:4]
        R = quat_to_rot9(q)
        H: list = []                                       # stacked rows, flat (m × 10)
        ys: list = []
        rs: list = []
        blocks: list = []                                  # [name, first row, rows, accepted, gate]

        if imu_ok and not sat and an > 0.2 * grav:
            # eq. 8: normalised accelerometer against the third row of R_OI, expressed in thigh axes
            # (R_TI z vs R_TI h, a constant rotation) so that R can be diagonal there: the thigh's own
            # acceleration (swing about the hip, stance about the ankle) lies in its sagittal x–z plane,
            # so only those two axes get the dynamic inflation; the lateral axis keeps σ_a/g.
            # The sensor noise is white (σ_a/g per sample); the dynamic part is correlated over
            # accel_corr_time_s, hence its √(τ/Δt) scaling.
            s_lat = pr.sigma_accel / grav
            s_dyn = (pr.accel_dyn_gain * abs(an - grav) + pr.accel_gyro_gain * gn) / grav * self._corr
            v_sag = s_lat * s_lat + s_dyn * s_dyn
            v_lat = s_lat * s_lat
            Jg0, Jg1, Jg2 = gravity_direction_rows(q)
            e = (a0 / an - R[6], a1 / an - R[7], a2 / an - R[8])
            if self._rti_identity:
                H += Jg0 + _ZERO6 + Jg1 + _ZERO6 + Jg2 + _ZERO6
                ys += e
            else:
                T = self.model.R_TI9
                for i in (0, 3, 6):
                    t0, t1, t2 = T[i], T[i + 1], T[i + 2]
                    H += [t0 * Jg0[j] + t1 * Jg1[j] + t2 * Jg2[j] for j in range(4)] + _ZERO6
                ys += rot9_apply(T, e)
            rs += (v_sag, v_lat, v_sag)
            blocks.append(["accel", 0, 3, True, pr.gate_accel])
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
            elif not (isfinite(lr) and pr.lidar_min_m <= lr <= pr.lidar_max_m):
                C["lidar_rejected"] += 1
            else:
                ell, dq_, dpz = self.model.lidar_length_fast(q, R, xl[6])   # eq. 10
                if isfinite(ell):
                    lidar_ok = True
                    blocks.append(["lidar", len(ys), 1, True, pr.gate_lidar])
                    H += dq_ + [0.0, 0.0, dpz, 0.0, 0.0, 0.0]
                    ys.append(lr - ell)
                    rs.append(pr.sigma_lidar ** 2)
                else:
                    C["lidar_rejected"] += 1

        if toe_active:
            toe = rot9_apply(R, c_toe)                     # eq. 12: toe at the origin, z3 = 0
            Jt0, Jt1, Jt2 = drot_vec_dq_rows(q, c_toe)
            blocks.append(["toe", len(ys), 3, True, pr.gate_toe])
            H += Jt0 + _P_ROWS[0] + Jt1 + _P_ROWS[1] + Jt2 + _P_ROWS[2]
            ys += (-(toe[0] + xl[4]), -(toe[1] + xl[5]), -(toe[2] + xl[6]))
            vf = pr.sigma_foot ** 2
            rs += (vf, vf, vf)

        # Σ is kept on the tangent space of the unit quaternion, P = I − q qᵀ (q block).  The homogeneous
        # R(q) of the leg model makes every Jacobian partly radial (∂(R c)/∂q · q = 2 R c), so p and v pick
        # up correlations with the radial direction, whose variance is ~0; the Σ⁻¹-metric projection of
        # eq. 16 would then "fix" |q| = 1 by moving p, v and the tilt.  With Σ q = ε q it is the plain
        # radial normalisation.  P is folded into the Joseph form: P(I − KH) Σ (·)ᵀ + PK R (PK)ᵀ.
        Kt = None
        if blocks:
            m = len(ys)
            Hm = np.array(H, float).reshape(m, N)       # (lists convert 2× faster with the dtype given)
            PHt = _dot(Sigma, Hm.T)                     # (np.dot: less call overhead than @ on tiny arrays)
            S = _dot(Hm, PHt)
            r_a = np.array(rs, float)
            S.reshape(-1)[_DIAG[m]] += r_a
            if not self._gate_all(S.tolist(), ys, blocks):
                keep = [i for b in blocks if b[3] for i in range(b[1], b[1] + b[2])]
                if keep:
                    Hm, PHt, S = Hm[keep], PHt[:, keep], S[np.ix_(keep, keep)]
                    ys = [ys[i] for i in keep]
                    r_a = r_a[keep]
                else:
                    ys = []
            if ys:
                try:
                    Kt = spd_solve(S, PHt.T)               # eq. 5, Kᵀ = S⁻¹ H Σ
                except (np.linalg.LinAlgError, ValueError):
                    self._diverge("innovation covariance not positive definite")
        if Kt is not None:
            dx = _dot(np.array(ys, float), Kt).tolist()   # eq. 6
            xl = [u + d for u, d in zip(xl, dx)]
        # |q| = 1 (eq. 16) by the radial move, the Σ⁻¹-nearest one with Σ q = ε q: the projection's first step
        w, a, b, cq = xl[0:4]
        s = _inv_norm(w * w + a * a + b * b + cq * cq)
        w, a, b, cq = w * s, a * s, b * s, cq * s
        xl[0:4] = w, a, b, cq
        x = np.array(xl, float)
        qq = (w * w, w * a, w * b, w * cq, a * w, a * a, a * b, a * cq,
              b * w, b * a, b * b, b * cq, cq * w, cq * a, cq * b, cq * cq)
        P = self._P
        P.reshape(-1)[_QQ_IDX] = (1.0 - qq[0], -qq[1], -qq[2], -qq[3], -qq[4], 1.0 - qq[5], -qq[6], -qq[7],
                                 -qq[8], -qq[9], 1.0 - qq[10], -qq[11], -qq[12], -qq[13], -qq[14], 1.0 - qq[15])
        if Kt is not None:
            PK = _dot(P, Kt.T)
            A = P - _dot(PK, Hm)
            Sigma = _dot(_dot(A, Sigma), A.T) + _dot(PK * r_a, PK.T)   # eq. 7, Joseph form (with P)
        else:
            Sigma = _dot(_dot(P, Sigma), P)
        Sigma += (_EYE10 - P) * _EPS_RADIAL                # ε q qᵀ in the q block (I − P is q qᵀ there, 0 elsewhere)
        Sigma = 0.5 * (Sigma + Sigma.T)
        lidar_used = False
        for b_ in blocks:
            if b_[0] == "lidar":
                lidar_used = lidar_ok and b_[3]
                if lidar_used:
                    C["lidar_used"] += 1
            elif b_[0] == "toe" and b_[3]:
                C["toe_used"] += 1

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
        """Mahalanobis gate of each block, d² = yᵀ (H Σ Hᵀ + R)⁻¹ y ≤ gate (the diagonal block of S).

        Marks rejected blocks and counts them; True when every block passed.
        """
        ok = True
        for b in blocks:
            name, i0, n, _, gate = b
            if n == 1:
                y = ys[i0]
                d2 = y * y / S[i0][i0]
            else:
                d2 = _mahalanobis3(S[i0][i0:i0 + 3], S[i0 + 1][i0:i0 + 3], S[i0 + 2][i0:i0 + 3], ys[i0:i0 + 3])
            if d2 <= gate:                                 # NaN fails too
                self._consec[name] = 0
            else:
                b[3] = ok = False
                self.counters[name + "_gated"] += 1
                self._consec[name] += 1
        return ok

    @staticmethod
    def _predict_values(xl: list, gyro, accel, dt: float, g: float):
        """f(x, u) of eq. 1 (a list) and the 70 entries of [F B] that depend on (x, u), in ``_M_IDX`` order
        and without their factors ``_m_scale(dt)``."""
        q = xl[0:4]
        qn, MR, Bq = _quat_step(q, (0.5 * dt * gyro[0], 0.5 * dt * gyro[1], 0.5 * dt * gyro[2]))
        R = quat_to_rot9(q)
        a0, a1, a2 = accel
        aw0 = R[0] * a0 + R[1] * a1 + R[2] * a2
        aw1 = R[3] * a0 + R[4] * a1 + R[5] * a2
        aw2 = R[6] * a0 + R[7] * a1 + R[8] * a2 - g
        hdt2 = 0.5 * dt * dt
        px, py, pz, vx, vy, vz = xl[4:10]
        xn = [*qn, px + dt * vx + hdt2 * aw0, py + dt * vy + hdt2 * aw1, pz + dt * vz + hdt2 * aw2,
              vx + dt * aw0, vy + dt * aw1, vz + dt * aw2]
        dRa = drot_vec_dq_rows(q, accel)                 # ∂(R(q) a)/∂q, three rows of 4
        # the blocks of _FB_BLOCKS, in its order, without their factors: M_R (4×4), ∂(R a)/∂q for p and
        # for v (3×4 each), ∂(q ⊗ exp φ)/∂φ (its 3 columns of 4), R for p and for v (3×3 each)
        return xn, [*MR, *dRa[0], *dRa[1], *dRa[2], *dRa[0], *dRa[1], *dRa[2], *Bq[0], *Bq[1], *Bq[2], *R, *R]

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


def _inv_norm(n2: float) -> float:
    """1/√n2, NaN (not an exception) for a zero or non-finite n2: the divergence checks then reset."""
    return 1.0 / math.sqrt(n2) if 0.0 < n2 < math.inf else math.nan


_EYE10 = np.eye(N)


def _mahalanobis3(r0, r1, r2, y) -> float:
    """yᵀ S⁻¹ y for a 3×3 SPD S given by its rows, in closed form (numpy's solve costs more than the rest)."""
    a, b, c = r0
    d, e, f = r1
    g, h, i = r2
    A, B, Cc = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * Cc
    y0, y1, y2 = y
    return (y0 * (A * y0 - (b * i - c * h) * y1 + (b * f - c * e) * y2)
            + y1 * (B * y0 + (a * i - c * g) * y1 - (a * f - c * d) * y2)
            + y2 * (Cc * y0 - (a * h - b * g) * y1 + (a * e - b * d) * y2)) / det


def _mahalanobis(S: list, y: list) -> float:
    """yᵀ S⁻¹ y for a 1×1 or 3×3 SPD S (lists), in closed form."""
    if len(y) == 1:
        return y[0] * y[0] / S[0][0]
    return _mahalanobis3(S[0], S[1], S[2], y)
