"""Compiled twin of the EKF's stacked update (paper eqs. 5–15; :meth:`LegEKF.step`, its update part).

The rows of eq. 8 (normalised accelerometer, in thigh axes), eq. 10 (LIDAR beam length) and eq. 12
(stance toe at the origin) are stacked; each block is gated on its Mahalanobis distance (the diagonal
block of S = H Σ Hᵀ + R), the accepted rows update x by one Cholesky solve (eqs. 5–6), the quaternion is
renormalised and Σ follows the Joseph form folded with the tangent-space projector P (eq. 7; see
:mod:`services.estimation.ekf`).  Same order of decisions as the reference, so gating is identical.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.jit import njit
from services.estimation.kernel_layout import (C_ACCEL_GATED, C_ACCEL_SKIPPED, C_LIDAR_GATED, C_LIDAR_INVALID,
                                               C_LIDAR_REJ, C_LIDAR_USED, C_TOE_GATED, C_TOE_USED, CONSEC0, M_BEAM,
                                               M_LID, M_RTI, M_RTI_IDENTITY, N, P_DYN, P_G, P_GATE_A, P_GATE_L,
                                               P_GATE_T, P_GYRO_GAIN, P_LMAX, P_LMIN, P_SA, P_SF, P_SL,
                                               P_USE_LIDAR, P_CORR)
from services.estimation.kernel_predict import drot_rows, rot9

EPS_RADIAL = 1e-12
_GATED = (C_ACCEL_GATED, C_LIDAR_GATED, C_TOE_GATED)


@njit
def drot_z(w, a, b, c, v0, v1, v2, out, o):
    """:func:`~services.common.leg_model.drot_vec_dq_z` into out[o:o + 4]."""
    out[o] = 2 * (w * v2 + a * v1 - b * v0)
    out[o + 1] = 2 * (c * v0 - a * v2 + w * v1)
    out[o + 2] = 2 * (c * v1 - b * v2 - w * v0)
    out[o + 3] = 2 * (a * v0 + b * v1 + c * v2)


@njit
def mahalanobis3(S, i0, y0, y1, y2):
    """yᵀ S⁻¹ y for the 3×3 block S[i0:i0+3, i0:i0+3] (the reference's closed form, ``_mahalanobis3``)."""
    a, b, c = S[i0, i0], S[i0, i0 + 1], S[i0, i0 + 2]
    d, e, f = S[i0 + 1, i0], S[i0 + 1, i0 + 1], S[i0 + 1, i0 + 2]
    g, h, i = S[i0 + 2, i0], S[i0 + 2, i0 + 1], S[i0 + 2, i0 + 2]
    A, B, Cc = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * Cc
    return (y0 * (A * y0 - (b * i - c * h) * y1 + (b * f - c * e) * y2)
            + y1 * (B * y0 + (a * i - c * g) * y1 - (a * f - c * d) * y2)
            + y2 * (Cc * y0 - (a * h - b * g) * y1 + (a * e - b * d) * y2)) / det


@njit
def chol_factor(S, m, L):
    """L Lᵀ = S[:m, :m] (lower L); False when a pivot is not positive (LAPACK dpotrf's test)."""
    for j in range(m):
        d = S[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, m):
            v = S[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / d
    return True


@njit
def update(xn, Sg, imu_ok, sat, an, gn, a0, a1, a2, has_lidar, lr, lidar_valid, toe_active, c_toe, pa, md, si,
           cnt, out_S):
    """Eqs. 5–15 on the prediction (xn, Sg); xn is updated in place and Σ⁺ written to ``out_S``.

    Returns (lidar_used, pd_ok): pd_ok False when S of the accepted rows is not positive definite (then no
    correction is applied and the caller declares the filter diverged, as the reference does)."""
    grav = pa[P_G]
    w, qa, qb, qc = xn[0], xn[1], xn[2], xn[3]
    R = np.empty(9)
    rot9(w, qa, qb, qc, R)
    H = np.zeros((7, N))
    ys = np.empty(7)
    rs = np.empty(7)
    b_kind = np.empty(3, np.int64)      # 0 accel, 1 lidar, 2 toe
    b_start = np.empty(3, np.int64)
    b_n = np.empty(3, np.int64)
    b_ok = np.empty(3, np.bool_)
    b_gate = np.empty(3)
    nb = 0
    m = 0
    if imu_ok and not sat and an > 0.2 * grav:
        s_lat = pa[P_SA] / grav
        s_dyn = (pa[P_DYN] * abs(an - grav) + pa[P_GYRO_GAIN] * gn) / grav * pa[P_CORR]
        v_sag = s_lat * s_lat + s_dyn * s_dyn
        v_lat = s_lat * s_lat
        # ∂h1/∂q (eq. 8): gravity_direction_rows
        Jg = np.empty((3, 4))
        Jg[0, 0], Jg[0, 1], Jg[0, 2], Jg[0, 3] = -2 * qb, 2 * qc, -2 * w, 2 * qa
        Jg[1, 0], Jg[1, 1], Jg[1, 2], Jg[1, 3] = 2 * qa, 2 * w, 2 * qc, 2 * qb
        Jg[2, 0], Jg[2, 1], Jg[2, 2], Jg[2, 3] = 2 * w, -2 * qa, -2 * qb, 2 * qc
        e0, e1, e2 = a0 / an - R[6], a1 / an - R[7], a2 / an - R[8]
        if md[M_RTI_IDENTITY] != 0.0:
            for i in range(3):
                for j in range(4):
                    H[i, j] = Jg[i, j]
            ys[0], ys[1], ys[2] = e0, e1, e2
        else:
            for i in range(3):
                t0, t1, t2 = md[M_RTI + 3 * i], md[M_RTI + 3 * i + 1], md[M_RTI + 3 * i + 2]
                for j in range(4):
                    H[i, j] = t0 * Jg[0, j] + t1 * Jg[1, j] + t2 * Jg[2, j]
                ys[i] = t0 * e0 + t1 * e1 + t2 * e2
        rs[0], rs[1], rs[2] = v_sag, v_lat, v_sag
        b_kind[nb], b_start[nb], b_n[nb], b_ok[nb], b_gate[nb] = 0, 0, 3, True, pa[P_GATE_A]
        nb += 1
        m = 3
    else:
        cnt[C_ACCEL_SKIPPED] += 1

    lidar_ok = False
    if pa[P_USE_LIDAR] != 0.0 and has_lidar:
        if not lidar_valid:
            cnt[C_LIDAR_INVALID] += 1
        elif not (math.isfinite(lr) and pa[P_LMIN] <= lr <= pa[P_LMAX]):
            cnt[C_LIDAR_REJ] += 1
        else:
            # eq. 10: LegModel.lidar_length_fast
            l0, l1, l2 = md[M_LID], md[M_LID + 1], md[M_LID + 2]
            d0, d1, d2 = md[M_BEAM], md[M_BEAM + 1], md[M_BEAM + 2]
            lid0_z = xn[6] + R[6] * l0 + R[7] * l1 + R[8] * l2
            d_z = R[6] * d0 + R[7] * d1 + R[8] * d2
            if d_z >= -1e-6:
                cnt[C_LIDAR_REJ] += 1
            else:
                ell = -lid0_z / d_z
                if math.isfinite(ell):
                    dl = np.empty(4)
                    dd = np.empty(4)
                    drot_z(w, qa, qb, qc, l0, l1, l2, dl, 0)
                    drot_z(w, qa, qb, qc, d0, d1, d2, dd, 0)
                    k = lid0_z / (d_z * d_z)
                    ii = -1.0 / d_z
                    lidar_ok = True
                    b_kind[nb], b_start[nb], b_n[nb], b_ok[nb], b_gate[nb] = 1, m, 1, True, pa[P_GATE_L]
                    nb += 1
                    for j in range(4):
                        H[m, j] = ii * dl[j] + k * dd[j]
                    H[m, 6] = ii
                    ys[m] = lr - ell
                    rs[m] = pa[P_SL] ** 2
                    m += 1
                else:
                    cnt[C_LIDAR_REJ] += 1

    if toe_active:
        # eq. 12: toe at the origin
        Jt = np.empty((3, 4))
        drot_rows(w, qa, qb, qc, c_toe[0], c_toe[1], c_toe[2], Jt)
        b_kind[nb], b_start[nb], b_n[nb], b_ok[nb], b_gate[nb] = 2, m, 3, True, pa[P_GATE_T]
        nb += 1
        vf = pa[P_SF] ** 2
        for i in range(3):
            toe_i = R[3 * i] * c_toe[0] + R[3 * i + 1] * c_toe[1] + R[3 * i + 2] * c_toe[2]
            for j in range(4):
                H[m + i, j] = Jt[i, j]
            H[m + i, 4 + i] = 1.0
            ys[m + i] = -(toe_i + xn[4 + i])
            rs[m + i] = vf
        m += 3

    pd_ok = True
    m_keep = 0
    Kt = np.empty((7, N))
    Hk = np.empty((7, N))
    rk = np.empty(7)
    if nb > 0:
        # PHt = Σ Hᵀ, S = H Σ Hᵀ + R
        PHt = np.empty((N, 7))
        for i in range(N):                     # (H is zero in the velocity columns 7–9)
            for r in range(m):
                v = 0.0
                for k in range(7):
                    v += Sg[i, k] * H[r, k]
                PHt[i, r] = v
        S = np.empty((7, 7))
        for r in range(m):
            for c in range(m):
                v = 0.0
                for k in range(7):
                    v += H[r, k] * PHt[k, c]
                S[r, c] = v
            S[r, r] += rs[r]
        # the gates, block by block (LegEKF._gate_all)
        for bi in range(nb):
            i0 = b_start[bi]
            if b_n[bi] == 1:
                d2 = ys[i0] * ys[i0] / S[i0, i0]
            else:
                d2 = mahalanobis3(S, i0, ys[i0], ys[i0 + 1], ys[i0 + 2])
            kind = b_kind[bi]
            if d2 <= b_gate[bi]:                    # NaN fails too
                si[CONSEC0 + kind] = 0
            else:
                b_ok[bi] = False
                cnt[_GATED[kind]] += 1
                si[CONSEC0 + kind] += 1
        keep = np.empty(7, np.int64)
        for bi in range(nb):
            if b_ok[bi]:
                for i in range(b_start[bi], b_start[bi] + b_n[bi]):
                    keep[m_keep] = i
                    m_keep += 1
        if m_keep > 0:
            Sk = np.empty((7, 7))
            yk = np.empty(7)
            for r in range(m_keep):
                yk[r] = ys[keep[r]]
                rk[r] = rs[keep[r]]
                for c in range(m_keep):
                    Sk[r, c] = S[keep[r], keep[c]]
                for k in range(N):
                    Hk[r, k] = H[keep[r], k]
            L = np.zeros((7, 7))
            if not chol_factor(Sk, m_keep, L):
                pd_ok = False
                m_keep = 0
            else:
                # Kᵀ = S⁻¹ H Σ (eq. 5), column by column of (H Σ) = PHtᵀ
                z = np.empty(7)
                for col in range(N):
                    for r in range(m_keep):
                        v = PHt[col, keep[r]]
                        for k in range(r):
                            v -= L[r, k] * z[k]
                        z[r] = v / L[r, r]
                    for r in range(m_keep - 1, -1, -1):
                        v = z[r]
                        for k in range(r + 1, m_keep):
                            v -= L[k, r] * z[k]
                        z[r] = v / L[r, r]
                    for r in range(m_keep):
                        Kt[r, col] = z[r]
                for j in range(N):                 # eq. 6: x += Kᵀᵀ y
                    v = 0.0
                    for r in range(m_keep):
                        v += yk[r] * Kt[r, j]
                    xn[j] += v

    # |q| = 1 (eq. 16) by the radial move (the projection's first step)
    n2 = xn[0] * xn[0] + xn[1] * xn[1] + xn[2] * xn[2] + xn[3] * xn[3]
    s = 1.0 / math.sqrt(n2) if 0.0 < n2 < math.inf else math.nan
    for i in range(4):
        xn[i] *= s
    P = np.zeros((N, N))
    for i in range(4):
        for j in range(4):
            P[i, j] = (1.0 if i == j else 0.0) - xn[i] * xn[j]
    for i in range(4, N):
        P[i, i] = 1.0
    A = np.empty((N, N))
    PK = np.empty((N, 7))
    # A = P − PK H; P is the identity outside the q block and H is zero in the velocity columns, so
    # A[:, 7:] = I[:, 7:] and only A[:, :7] is formed.
    if m_keep > 0:
        for r in range(m_keep):
            for i in range(4):
                PK[i, r] = P[i, 0] * Kt[r, 0] + P[i, 1] * Kt[r, 1] + P[i, 2] * Kt[r, 2] + P[i, 3] * Kt[r, 3]
            for i in range(4, N):
                PK[i, r] = Kt[r, i]
        for i in range(N):
            for j in range(7):
                v = P[i, j]
                for r in range(m_keep):
                    v -= PK[i, r] * Hk[r, j]
                A[i, j] = v
    else:
        for i in range(N):
            for j in range(7):
                A[i, j] = P[i, j]
    T = np.empty((N, N))
    for i in range(N):
        for j in range(N):
            v = 0.0
            for k in range(7):
                v += A[i, k] * Sg[k, j]
            if i >= 7:
                v += Sg[i, j]
            T[i, j] = v
    for i in range(N):
        for j in range(i, N):
            v = 0.0
            for k in range(7):
                v += T[i, k] * A[j, k]
            if j >= 7:
                v += T[i, j]
            if m_keep > 0:
                for r in range(m_keep):
                    v += PK[i, r] * rk[r] * PK[j, r]
            if i < 4 and j < 4:
                v += ((1.0 if i == j else 0.0) - P[i, j]) * EPS_RADIAL
            out_S[i, j] = v
            out_S[j, i] = v

    lidar_used = False
    for bi in range(nb):
        if b_kind[bi] == 1:
            lidar_used = lidar_ok and b_ok[bi]
            if lidar_used:
                cnt[C_LIDAR_USED] += 1
        elif b_kind[bi] == 2 and b_ok[bi]:
            cnt[C_TOE_USED] += 1
    return lidar_used, pd_ok
