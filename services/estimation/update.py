"""The EKF's update stage helpers (paper eqs. 5–15): the Mahalanobis gate of each stacked block.

A block's innovation y is accepted when d² = yᵀ (H Σ Hᵀ + R)⁻¹ y (the block's diagonal part of S) is at most
its gate (a χ² quantile: ``ekf.gate_*``); the 1×1 and 3×3 solves are in closed form (numpy's solve costs more
than the rest).  The stacked update itself is :meth:`~services.estimation.ekf.LegEKF.step`; its compiled twin
is :mod:`services.estimation.kernel_update`.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.leg_model import drot_vec_dq_rows, gravity_direction_rows, quat_to_rot9, rot9_apply
from services.estimation.projection import spd_solve

N = 10
_ZERO6 = [0.0] * 6
_P_ROWS = ([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
_QQ_IDX = np.array([i * N + j for i in range(4) for j in range(4)], dtype=np.intp)   # the q block of a (10, 10)
_DIAG = {n: np.arange(0, n * n, n + 1) for n in range(1, N + 1)}                    # flat diagonal of an (n, n)
_EPS_RADIAL = 1e-12          # variance kept along q itself so Σ stays positive definite
_EYE10 = np.eye(N)
_dot = np.dot


def _inv_norm(n2: float) -> float:
    """1/√n2, NaN (not an exception) for a zero or non-finite n2: the divergence checks then reset."""
    return 1.0 / math.sqrt(n2) if 0.0 < n2 < math.inf else math.nan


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


def gate_blocks(ekf, S: list, ys: list, blocks: list) -> bool:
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
            ekf._consec[name] = 0
        else:
            b[3] = ok = False
            ekf.counters[name + "_gated"] += 1
            ekf._consec[name] += 1
    return ok


def stacked_update(ekf, xl: list, Sigma: np.ndarray, imu_ok: bool, sat: bool, an: float, gn: float, accel,
                   lidar_range, lidar_valid: bool, toe_active: bool, c_toe) -> tuple[list, np.ndarray, np.ndarray, bool]:
    """Eqs. 5–15 on the prediction (xl, Σ⁻) of :class:`~services.estimation.ekf.LegEKF` ``ekf``: the stacked,
    gated update with the Joseph form folded with the tangent-space projector; returns (xl, x, Σ⁺, lidar_used)
    with the quaternion renormalised.  Counts into ``ekf.counters``; a non-PD S declares divergence."""
    pr = ekf.params
    C = ekf.counters
    isfinite = math.isfinite
    grav = pr.gravity
    a0, a1, a2 = accel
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
        s_dyn = (pr.accel_dyn_gain * abs(an - grav) + pr.accel_gyro_gain * gn) / grav * ekf._corr
        v_sag = s_lat * s_lat + s_dyn * s_dyn
        v_lat = s_lat * s_lat
        Jg0, Jg1, Jg2 = gravity_direction_rows(q)
        e = (a0 / an - R[6], a1 / an - R[7], a2 / an - R[8])
        if ekf._rti_identity:
            H += Jg0 + _ZERO6 + Jg1 + _ZERO6 + Jg2 + _ZERO6
            ys += e
        else:
            T = ekf.model.R_TI9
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
            ell, dq_, dpz = ekf.model.lidar_length_fast(q, R, xl[6])   # eq. 10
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
        if not gate_blocks(ekf, S.tolist(), ys, blocks):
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
                ekf._diverge("innovation covariance not positive definite")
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
    P = ekf._P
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
    return xl, x, Sigma, lidar_used
