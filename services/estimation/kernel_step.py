"""The compiled EKF step (paper eqs. 1–23) and its batch entry point: one call per 10-frame sensor batch.

:func:`ekf_step` is :meth:`LegEKF.step` over the fixed-size arrays of :mod:`~services.estimation.kernel_layout`:
input checks, stance timing and the re-anchoring of the step frame (with the issue-14 first-anchor tilt check
and the re-initialisation of a diverged filter), predict (:mod:`~services.estimation.kernel_predict`), the
gated stacked update (:mod:`~services.estimation.kernel_update`), the projection
(:mod:`~services.estimation.kernel_project`) and the divergence checks, in the reference's order, so that every
decision (gates, re-initialisations, divergences) is the reference's.  :func:`ekf_batch` steps frames in turn;
it stops before a frame whose projection needs piqp (rare: no closed-form active set fits), which the caller
steps with the reference from the same state.  Each step works on copies of the state and commits them at its
end, so a frame that stops is left untouched.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.jit import njit
from services.estimation.kernel_layout import (ANCHORED, ANKLE, C_ANCHORS, C_DIVERGENCES, C_IMU_REJ, C_IMU_SAT,
                                               C_JOINTS_REJ, C_PACTIVE, C_PQP_CALLS, C_PQP_FAIL, C_PSKIP,
                                               C_PUNCONV, C_REINITS, C_STEPS, CONSEC0, DIVERGED, END_T, I_A0,
                                               I_A1, I_A2, I_ANKLE, I_G0, I_G1, I_G2, I_HAS_LIDAR, I_KNEE,
                                               I_LIDAR, I_LIDAR_VALID, I_SAT, I_STANCE, I_T, INIT, KNEE, M_AH,
                                               M_FEMUR, M_HEEL, M_HIP, M_LID, M_LS, M_LT, M_RI, M_RTI, M_RTIT,
                                               M_TOE, N, NC, NI, NM, NO, NP, O_ANKLE, O_COV, O_DIVERGED, O_HIP_H, O_KNEE,
                                               O_LIDAR_USED, O_PTS, O_STANCE, O_THIGH, O_TOE_ACTIVE, O_X,
                                               ONSET_T, P_ARANGE, P_DT, P_G, P_GRANGE, P_IMPACT, P_INIT_POS,
                                               P_INIT_TILT, P_INIT_VEL, P_MAX_CONSEC, P_MAX_POS, P_MIN_SWING,
                                               P_SA, P_SG, P_TAU, P_TOE_DELAY, PS_ACTIVE, PS_QP, PS_QPFAIL,
                                               PS_SKIP, PS_UNCONV, SF, SI, SIG0, STANCE, T_LAST, TILT_AGE,
                                               TILT_G, TILT_HAS_G, TILT_STARTED, WHY, WHY_GATED, WHY_K,
                                               WHY_NONFINITE, WHY_POS_STD, WHY_PROJ_SINGULAR, WHY_S_NOT_PD,
                                               WHY_VAL, X0)
from services.estimation.kernel_predict import predict, predict_cov, rot9
from services.estimation.kernel_project import NEED_PIQP, SINGULAR, project
from services.estimation.kernel_update import EPS_RADIAL, update

DONE, STOPPED = 0, 1


# ---------------------------------------------------------------- kinematics and orientation helpers

@njit
def imu_points(md, knee, ankle, c):
    """:meth:`LegModel.imu_frame_points_fast`: knee, ankle, heel, toe in IMU coordinates into c (4, 3)."""
    Lt, Ls, ah = md[M_LT], md[M_LS], md[M_AH]
    sk, ck = math.sin(knee), math.cos(knee)
    f = knee - ankle
    sf, cf = math.sin(f), math.cos(f)
    ax, az = -Ls * sk, -Lt - Ls * ck
    tf, hb = md[M_TOE], md[M_HEEL]
    r0, r1, r2 = md[M_RI], md[M_RI + 1], md[M_RI + 2]
    v = np.empty((4, 3))
    v[0, 0], v[0, 1], v[0, 2] = -r0, -r1, -Lt - r2
    v[1, 0], v[1, 1], v[1, 2] = ax - r0, -r1, az - r2
    v[2, 0], v[2, 1], v[2, 2] = ax - cf * hb - sf * ah - r0, -r1, az + sf * hb - cf * ah - r2
    v[3, 0], v[3, 1], v[3, 2] = ax + cf * tf - sf * ah - r0, -r1, az - sf * tf - cf * ah - r2
    for k in range(4):
        for i in range(3):
            c[k, i] = (md[M_RTIT + 3 * i] * v[k, 0] + md[M_RTIT + 3 * i + 1] * v[k, 1]
                       + md[M_RTIT + 3 * i + 2] * v[k, 2])


@njit
def rot_to_quat(R, q):
    """:func:`~services.common.leg_model.rot_to_quat` of R (3, 3) into q (4,), unit, w ≥ 0."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q[0] = 0.25 * s
        q[1] = (R[2, 1] - R[1, 2]) / s
        q[2] = (R[0, 2] - R[2, 0]) / s
        q[3] = (R[1, 0] - R[0, 1]) / s
    else:
        i = 0
        if R[1, 1] > R[i, i]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sgn = 1.0 if q[0] / n >= 0 else -1.0
    for i in range(4):
        q[i] = sgn * (q[i] / n)


@njit
def _mat_rti(md, A, out):
    """out = A @ R_TI for A (3, 3)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * md[M_RTI + j] + A[i, 1] * md[M_RTI + 3 + j] + A[i, 2] * md[M_RTI + 6 + j]


@njit
def foot_flat_quat(md, knee, ankle, q):
    """:func:`~services.estimation.tilt.foot_flat_quat`: thigh pitch = knee − ankle, no roll or yaw."""
    a = -(knee - ankle)
    c, s = math.cos(a), math.sin(a)
    Ry = np.zeros((3, 3))
    Ry[0, 0], Ry[0, 2], Ry[1, 1], Ry[2, 0], Ry[2, 2] = c, s, 1.0, -s, c
    Rm = np.empty((3, 3))
    _mat_rti(md, Ry, Rm)
    rot_to_quat(Rm, q)


@njit
def tilt_quat(md, a0, a1, a2, q):
    """``LegEKF._tilt_quat``: zero thigh yaw, up direction from the accelerometer."""
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    R = np.empty((3, 3))
    if not math.isfinite(n) or n < 1e-3:
        for i in range(3):
            for j in range(3):
                R[i, j] = md[M_RTI + 3 * i + j]
        rot_to_quat(R, q)
        return
    u0, u1, u2 = a0 / n, a1 / n, a2 / n
    v0 = md[M_RTI] * u0 + md[M_RTI + 1] * u1 + md[M_RTI + 2] * u2
    v1 = md[M_RTI + 3] * u0 + md[M_RTI + 4] * u1 + md[M_RTI + 5] * u2
    v2 = md[M_RTI + 6] * u0 + md[M_RTI + 7] * u1 + md[M_RTI + 8] * u2
    roll = math.atan2(v1, v2)
    pitch = math.atan2(-v0, math.hypot(v1, v2))
    # rpy_matrix((deg roll, deg pitch, 0)): degrees and back, as the reference does
    r = (roll * (180.0 / math.pi)) * (math.pi / 180.0)
    p = (pitch * (180.0 / math.pi)) * (math.pi / 180.0)
    cx, sx, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p)
    R[0, 0], R[0, 1], R[0, 2] = cy, sy * sx, sy * cx
    R[1, 0], R[1, 1], R[1, 2] = 0.0, cx, -sx
    R[2, 0], R[2, 1], R[2, 2] = -sy, cy * sx, cy * cx
    Rm = np.empty((3, 3))
    _mat_rti(md, R, Rm)
    rot_to_quat(Rm, q)


@njit
def pitch_error_deg(q, qr):
    """:func:`~services.estimation.tilt.pitch_error_deg`: angle between two IMU orientations' thigh axes."""
    A = np.empty(9)
    B = np.empty(9)
    rot9(q[0], q[1], q[2], q[3], A)
    rot9(qr[0], qr[1], qr[2], qr[3], B)
    tr = 0.0
    for i in range(3):
        v = 0.0
        for k in range(3):
            v += A[3 * i + k] * B[3 * i + k]     # (A Bᵀ)_ii
        tr += v
    c = (tr - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@njit
def reset(sf, si, pa, md, mode, a0, a1, a2, qin):
    """``LegEKF.reset``: mode 0 upright (no accelerometer), 1 tilt from (a0, a1, a2), 2 the orientation qin."""
    q = np.empty(4)
    if mode == 2:
        for i in range(4):
            q[i] = qin[i]
    elif mode == 1:
        tilt_quat(md, a0, a1, a2, q)
    else:
        R = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                R[i, j] = md[M_RTI + 3 * i + j]
        rot_to_quat(R, q)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] = q[i] / n
    c = np.empty((4, 3))
    imu_points(md, sf[KNEE], sf[ANKLE], c)
    R9 = np.empty(9)
    rot9(q[0], q[1], q[2], q[3], R9)
    for i in range(N):
        sf[X0 + i] = 0.0
    for i in range(4):
        sf[X0 + i] = q[i]
    for i in range(3):
        sf[X0 + 4 + i] = -(R9[3 * i] * c[3, 0] + R9[3 * i + 1] * c[3, 1] + R9[3 * i + 2] * c[3, 2])
    sq = 0.5 * pa[P_INIT_TILT]
    for i in range(N * N):
        sf[SIG0 + i] = 0.0
    for i in range(4):
        for j in range(4):
            qq = q[i] * q[j]
            sf[SIG0 + N * i + j] = sq * sq * ((1.0 if i == j else 0.0) - qq) + EPS_RADIAL * qq
    for i in range(3):
        sf[SIG0 + N * (4 + i) + 4 + i] = pa[P_INIT_POS] ** 2
        sf[SIG0 + N * (7 + i) + 7 + i] = pa[P_INIT_VEL] ** 2
    si[INIT] = 1
    si[DIVERGED] = 0
    si[WHY] = 0
    for k in range(3):
        si[CONSEC0 + k] = 0


@njit
def _diverge(si, cnt, why):
    if si[DIVERGED] == 0:
        cnt[C_DIVERGENCES] += 1
    si[DIVERGED] = 1
    si[WHY] = why


@njit
def _tilt_accel(sf, si, pa, g):
    """GravityTracker.accel(): True and g filled once ready and non-zero."""
    if si[TILT_HAS_G] == 0 or not sf[TILT_AGE] >= pa[P_TAU]:
        return False
    n = math.sqrt(sf[TILT_G] ** 2 + sf[TILT_G + 1] ** 2 + sf[TILT_G + 2] ** 2)
    if not n > 1e-6:
        return False
    g[0], g[1], g[2] = sf[TILT_G], sf[TILT_G + 1], sf[TILT_G + 2]
    return True


# ---------------------------------------------------------------- the step

@njit
def ekf_step(sf, si, cnt, pa, md, f, o):
    """One 1 kHz sample ``f`` (NI,) → its estimate ``o`` (NO,); the state arrays are updated in place.

    Returns DONE, or STOPPED (nothing changed) when the projection would need piqp."""
    cnt[C_STEPS] += 1
    t = f[I_T]
    g0, g1, g2, a0, a1, a2 = f[I_G0], f[I_G1], f[I_G2], f[I_A0], f[I_A1], f[I_A2]
    imu_sat_in = f[I_SAT] != 0.0
    dt, grav = pa[P_DT], pa[P_G]
    imu_ok = (math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2) and math.isfinite(a0)
              and math.isfinite(a1) and math.isfinite(a2))
    if not imu_ok:
        g0 = g1 = g2 = a0 = a1 = a2 = 0.0
    elif not imu_sat_in:
        # GravityTracker.update
        if si[TILT_HAS_G] == 0:
            sf[TILT_G], sf[TILT_G + 1], sf[TILT_G + 2] = a0, a1, a2
            sf[TILT_AGE] = 0.0
            si[TILT_HAS_G] = 1
        else:
            t0_, t1_, t2_ = sf[TILT_G], sf[TILT_G + 1], sf[TILT_G + 2]
            c0 = t0_ - (g1 * t2_ - g2 * t1_) * dt
            c1 = t1_ - (g2 * t0_ - g0 * t2_) * dt
            c2 = t2_ - (g0 * t1_ - g1 * t0_) * dt
            k = dt / pa[P_TAU] if pa[P_TAU] > 0 else 1.0
            sf[TILT_G], sf[TILT_G + 1], sf[TILT_G + 2] = c0 + k * (a0 - c0), c1 + k * (a1 - c1), c2 + k * (a2 - c2)
            sf[TILT_AGE] += dt
    knee, ankle = f[I_KNEE], f[I_ANKLE]
    joints_ok = (math.isfinite(knee) and math.isfinite(ankle) and -0.6 < knee < 2.6 and -1.2 < ankle < 1.2)
    if joints_ok:
        sf[KNEE], sf[ANKLE] = knee, ankle
    else:
        cnt[C_JOINTS_REJ] += 1
    knee, ankle = sf[KNEE], sf[ANKLE]
    c = np.empty((4, 3))                 # knee, ankle, heel, toe in IMU coordinates
    imu_points(md, knee, ankle, c)
    c_toe = c[3]
    c_heel = c[2]
    qdummy = np.empty(4)
    if si[INIT] == 0:
        reset(sf, si, pa, md, 1 if imu_ok else 0, a0, a1, a2, qdummy)

    # ---- stance timing and re-anchoring of the step frame
    stance = f[I_STANCE] != 0.0
    if stance and si[STANCE] == 0:
        if t - sf[END_T] >= pa[P_MIN_SWING]:
            sf[ONSET_T] = t
            si[ANCHORED] = 0
            if pa[P_IMPACT] > 0:
                for i in range(7, 10):
                    sf[SIG0 + N * i + i] += pa[P_IMPACT] ** 2
    elif si[STANCE] != 0 and not stance:
        sf[END_T] = t
    si[STANCE] = 1 if stance else 0
    toe_active = stance and (t - sf[ONSET_T]) >= pa[P_TOE_DELAY] - 1e-9
    if toe_active and si[ANCHORED] == 0:
        si[ANCHORED] = 1
        first = si[TILT_STARTED] == 0
        si[TILT_STARTED] = 1
        q_flat = np.empty(4)
        have_flat = joints_ok and (first or si[DIVERGED] != 0)
        if have_flat:
            foot_flat_quat(md, knee, ankle, q_flat)
        perr = 0.0
        if first and have_flat:
            perr = pitch_error_deg(sf[X0:X0 + 4], q_flat)
        if si[DIVERGED] != 0 or (first and perr > 15.0):
            cnt[C_REINITS] += 1
            if have_flat:
                reset(sf, si, pa, md, 2, 0.0, 0.0, 0.0, q_flat)
            else:
                gt = np.empty(3)
                if _tilt_accel(sf, si, pa, gt):
                    reset(sf, si, pa, md, 1, gt[0], gt[1], gt[2], qdummy)
                else:
                    reset(sf, si, pa, md, 1 if imu_ok else 0, a0, a1, a2, qdummy)
        else:
            R9 = np.empty(9)
            rot9(sf[X0], sf[X0 + 1], sf[X0 + 2], sf[X0 + 3], R9)
            sf[X0 + 4] = -(R9[0] * c_toe[0] + R9[1] * c_toe[1] + R9[2] * c_toe[2])
            sf[X0 + 5] = -(R9[3] * c_toe[0] + R9[4] * c_toe[1] + R9[5] * c_toe[2])
            cnt[C_ANCHORS] += 1

    # ---- predict (eqs. 1–4)
    sat = imu_sat_in
    if imu_ok:
        gn = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        an = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        sat = sat or gn >= pa[P_GRANGE] or an >= pa[P_ARANGE]
        if sat:
            cnt[C_IMU_SAT] += 1
            sg, sa = pa[P_SG] * 100.0, pa[P_SA] * 100.0
        else:
            sg, sa = pa[P_SG], pa[P_SA]
    else:
        cnt[C_IMU_REJ] += 1
        gn, an = 0.0, grav
        sg, sa = 10.0 * pa[P_SG] + 0.5, 10.0 * pa[P_SA] + 5.0
        R0 = np.empty(9)
        rot9(sf[X0], sf[X0 + 1], sf[X0 + 2], sf[X0 + 3], R0)
        a0, a1, a2 = R0[6] * grav, R0[7] * grav, R0[8] * grav
    x = sf[X0:X0 + N]
    Sigma = sf[SIG0:SIG0 + N * N].reshape((N, N))
    xn = np.empty(N)
    M = np.empty((N, N + 6))
    Rw = np.empty(9)
    dRa = np.empty((3, 4))
    predict(x, g0, g1, g2, a0, a1, a2, dt, grav, xn, M, Rw, dRa)
    Sg = np.empty((N, N))
    T = np.empty((N, N))
    predict_cov(Sigma, M, sg, sa, Sg, T)

    # ---- updates (eqs. 5–15)
    Su = np.empty((N, N))
    lidar_used, pd_ok = update(xn, Sg, imu_ok, sat, an, gn, a0, a1, a2, f[I_HAS_LIDAR] != 0.0, f[I_LIDAR],
                               f[I_LIDAR_VALID] != 0.0, toe_active, c_toe, pa, md, si, cnt, Su)
    if not pd_ok:
        _diverge(si, cnt, WHY_S_NOT_PD)

    # ---- constraint projection (eqs. 16–23)
    xp = np.empty(N)
    st = project(xn, Su, c_toe, c_heel, toe_active, md, pa, si, sf, xp)
    if st == NEED_PIQP:
        return STOPPED
    if st == SINGULAR:
        _diverge(si, cnt, WHY_PROJ_SINGULAR)
        xp[:] = xn
    cnt[C_PQP_CALLS] = si[PS_QP]
    cnt[C_PQP_FAIL] = si[PS_QPFAIL]
    cnt[C_PUNCONV] = si[PS_UNCONV]
    cnt[C_PACTIVE] = si[PS_ACTIVE]
    cnt[C_PSKIP] = si[PS_SKIP]

    # ---- divergence checks
    fin = math.isfinite(np.sum(xp)) and math.isfinite(np.sum(Su))
    if not fin:
        _diverge(si, cnt, WHY_NONFINITE)
        reset(sf, si, pa, md, 1 if imu_ok else 0, a0, a1, a2, qdummy)   # (which clears the flag, as the reference's)
    else:
        pos_var = max(Su[4, 4], Su[5, 5], Su[6, 6])
        if pos_var > pa[P_MAX_POS] ** 2:
            _diverge(si, cnt, WHY_POS_STD)
            sf[WHY_VAL] = math.sqrt(pos_var)
        for k in range(3):
            nk = si[CONSEC0 + k]
            if nk > pa[P_MAX_CONSEC]:
                _diverge(si, cnt, WHY_GATED)
                si[WHY_K] = k
                sf[WHY_VAL] = nk
        for i in range(N):
            sf[X0 + i] = xp[i]
        for i in range(N):
            for j in range(N):
                sf[SIG0 + N * i + j] = Su[i, j]
    sf[T_LAST] = t

    # ---- the estimate
    for i in range(N):
        o[O_X + i] = sf[X0 + i]
        o[O_COV + i] = sf[SIG0 + N * i + i]
    R9 = np.empty(9)
    rot9(sf[X0], sf[X0 + 1], sf[X0 + 2], sf[X0 + 3], R9)
    p0, p1, p2 = sf[X0 + 4], sf[X0 + 5], sf[X0 + 6]
    pts = np.empty((7, 3))
    for k in range(4):
        pts[k, 0], pts[k, 1], pts[k, 2] = c[k, 0], c[k, 1], c[k, 2]
    for i in range(3):
        pts[4, i] = md[M_HIP + i]
        pts[5, i] = md[M_LID + i]
    for k in range(6):
        c0_, c1_, c2_ = pts[k, 0], pts[k, 1], pts[k, 2]
        o[O_PTS + 3 * k] = p0 + R9[0] * c0_ + R9[1] * c1_ + R9[2] * c2_
        o[O_PTS + 3 * k + 1] = p1 + R9[3] * c0_ + R9[4] * c1_ + R9[5] * c2_
        o[O_PTS + 3 * k + 2] = p2 + R9[6] * c0_ + R9[7] * c1_ + R9[8] * c2_
    o[O_PTS + 18], o[O_PTS + 19], o[O_PTS + 20] = p0, p1, p2
    fx = R9[0] * md[M_FEMUR] + R9[1] * md[M_FEMUR + 1] + R9[2] * md[M_FEMUR + 2]
    fz = R9[6] * md[M_FEMUR] + R9[7] * md[M_FEMUR + 1] + R9[8] * md[M_FEMUR + 2]
    o[O_THIGH] = math.atan2(fx, -fz)
    o[O_HIP_H] = o[O_PTS + 3 * 4 + 2]
    o[O_STANCE] = 1.0 if si[STANCE] != 0 else 0.0
    o[O_TOE_ACTIVE] = 1.0 if toe_active else 0.0
    o[O_LIDAR_USED] = 1.0 if lidar_used else 0.0
    o[O_KNEE] = knee
    o[O_ANKLE] = ankle
    o[O_DIVERGED] = 1.0 if si[DIVERGED] != 0 else 0.0
    return DONE


@njit
def ekf_batch(sf, si, cnt, pa, md, inp, out, start):
    """Steps frames ``inp[start:]`` in turn; returns the index of the first frame not stepped (``len(inp)``
    when all were): a frame whose projection needs piqp stops the batch with the state as before it."""
    wf = np.empty(SF)
    wi = np.empty(SI, np.int64)
    wc = np.empty(NC, np.int64)
    for i in range(start, inp.shape[0]):
        wf[:] = sf
        wi[:] = si
        wc[:] = cnt
        if ekf_step(wf, wi, wc, pa, md, inp[i], out[i]) == STOPPED:
            return i
        sf[:] = wf
        si[:] = wi
        cnt[:] = wc
    return inp.shape[0]


def warm_up() -> None:
    """Compile (or load) :func:`ekf_batch` with its one signature, on a neutral frame."""
    sf = np.zeros(SF)
    si = np.zeros(SI, np.int64)
    cnt = np.zeros(NC, np.int64)
    pa = np.zeros(NP)
    md = np.zeros(NM)
    inp = np.zeros((1, NI))
    out = np.zeros((1, NO))
    ekf_batch(sf, si, cnt, pa, md, inp, out, 0)
