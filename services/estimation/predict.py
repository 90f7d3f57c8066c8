"""The EKF's prediction stage (paper eqs. 1–4), the reference the compiled kernel_predict is tested against.

f(x, u) of eq. 1 with f_gyro = q ⊗ exp(ω Δt / 2) (the exact integral of a constant body rate), position
and velocity with R_OI(q_{t−1}); the Jacobian [F B] (10 × 16) as a table of blocks (:data:`_FB_BLOCKS`),
filled by :class:`~services.estimation.ekf.LegEKF` into a preallocated buffer; Q_t = B diag(σ_ω², σ_a²) Bᵀ
(eq. 2) and Σ⁻ = F Σ Fᵀ + Q (eq. 4) are :meth:`LegEKF._predict_cov`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.leg_model import drot_vec_dq_rows, quat_to_rot9

G = 9.81
N = 10
IQ, IP, IV = slice(0, 4), slice(4, 7), slice(7, 10)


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
    xn, vals = predict_values(xl, [float(v) for v in gyro], [float(v) for v in accel], dt, g)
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


def predict_values(xl: list, gyro, accel, dt: float, g: float):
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
