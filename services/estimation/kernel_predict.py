"""Compiled twin of :mod:`services.estimation.predict`: the EKF prediction (paper eqs. 1–4).

Same formulas as the reference (``LegEKF._predict_values``, ``_predict``, ``_predict_cov``), written
over fixed-size float64 arrays for numba: f(x, u) of eq. 1 with f_gyro = q ⊗ exp(ω Δt / 2), the
Jacobian [F B] (10 × 16), and Σ⁻ = F Σ Fᵀ + B diag(σ_ω² I, σ_a² I) Bᵀ (eqs. 2, 4).  The kinematic
helpers (``rot9``, ``drot_rows``) are the leg model's scalar fast path (:mod:`services.common.leg_model`).
"""
from __future__ import annotations

import math

from services.common.jit import njit

N = 10


@njit
def rot9(w, x, y, z, R):
    """:func:`~services.common.leg_model.quat_to_rot9` (homogeneous form) into R (9,)."""
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    R[0] = ww + xx - yy - zz
    R[1] = 2 * (x * y - w * z)
    R[2] = 2 * (x * z + w * y)
    R[3] = 2 * (x * y + w * z)
    R[4] = ww - xx + yy - zz
    R[5] = 2 * (y * z - w * x)
    R[6] = 2 * (x * z - w * y)
    R[7] = 2 * (y * z + w * x)
    R[8] = ww - xx - yy + zz


@njit
def drot_rows(w, a, b, c, v0, v1, v2, J):
    """:func:`~services.common.leg_model.drot_vec_dq_rows`: ∂(R(q) v)/∂q into J (3, 4)."""
    uv = a * v0 + b * v1 + c * v2
    J[0, 0] = 2 * (w * v0 + b * v2 - c * v1)
    J[0, 1] = 2 * uv
    J[0, 2] = 2 * (a * v1 - b * v0 + w * v2)
    J[0, 3] = 2 * (a * v2 - c * v0 - w * v1)
    J[1, 0] = 2 * (w * v1 + c * v0 - a * v2)
    J[1, 1] = 2 * (b * v0 - a * v1 - w * v2)
    J[1, 2] = 2 * uv
    J[1, 3] = 2 * (b * v2 - c * v1 + w * v0)
    J[2, 0] = 2 * (w * v2 + a * v1 - b * v0)
    J[2, 1] = 2 * (c * v0 - a * v2 + w * v1)
    J[2, 2] = 2 * (c * v1 - b * v2 - w * v0)
    J[2, 3] = 2 * uv


@njit
def predict(x, g0, g1, g2, a0, a1, a2, dt, grav, xn, M, R, dRa):
    """Eq. 1: xn = f(x, u); M = [F B] (10, 16).  R (9,) and dRa (3, 4) are work buffers."""
    w, a, b, c = x[0], x[1], x[2], x[3]
    p0, p1, p2 = 0.5 * dt * g0, 0.5 * dt * g1, 0.5 * dt * g2
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    th = math.sqrt(th2)
    d0 = math.cos(th)
    s = math.sin(th) / th if th > 1e-8 else 1.0 - th2 / 6.0
    d1, d2, d3 = s * p0, s * p1, s * p2
    xn[0] = w * d0 - a * d1 - b * d2 - c * d3
    xn[1] = w * d1 + a * d0 + b * d3 - c * d2
    xn[2] = w * d2 - a * d3 + b * d0 + c * d1
    xn[3] = w * d3 + a * d2 - b * d1 + c * d0
    for i in range(N):
        for j in range(N + 6):
            M[i, j] = 0.0
    for i in range(4, N):
        M[i, i] = 1.0
    for i in range(3):
        M[4 + i, 7 + i] = dt
    # ∂q/∂q = M_R(exp φ)
    M[0, 0], M[0, 1], M[0, 2], M[0, 3] = d0, -d1, -d2, -d3
    M[1, 0], M[1, 1], M[1, 2], M[1, 3] = d1, d0, d3, -d2
    M[2, 0], M[2, 1], M[2, 2], M[2, 3] = d2, -d3, d0, d1
    M[3, 0], M[3, 1], M[3, 2], M[3, 3] = d3, d2, -d1, d0
    if th > 1e-4:
        sj = s
        c2 = (d0 - s) / th2
    else:  # series: sin θ/θ ≈ 1 − θ²/6, (cos θ − sin θ/θ)/θ² ≈ −1/3 + θ²/30
        sj = 1.0 - th2 / 6.0
        c2 = -1.0 / 3.0 + th2 / 30.0
    hdt = 0.5 * dt
    for j in range(3):
        pj = p0 if j == 0 else (p1 if j == 1 else p2)
        # column j of ∂exp/∂φ: (−s_j φ_j, c₂ φ φ_j + s_j e_j); ∂(q ⊗ exp φ)/∂φ_j is q ⊗ that
        e0 = -sj * pj
        e1 = c2 * p0 * pj + (sj if j == 0 else 0.0)
        e2 = c2 * p1 * pj + (sj if j == 1 else 0.0)
        e3 = c2 * p2 * pj + (sj if j == 2 else 0.0)
        M[0, N + j] = (w * e0 - a * e1 - b * e2 - c * e3) * hdt
        M[1, N + j] = (a * e0 + w * e1 - c * e2 + b * e3) * hdt
        M[2, N + j] = (b * e0 + c * e1 + w * e2 - a * e3) * hdt
        M[3, N + j] = (c * e0 - b * e1 + a * e2 + w * e3) * hdt
    rot9(w, a, b, c, R)
    aw0 = R[0] * a0 + R[1] * a1 + R[2] * a2
    aw1 = R[3] * a0 + R[4] * a1 + R[5] * a2
    aw2 = R[6] * a0 + R[7] * a1 + R[8] * a2 - grav
    hdt2 = 0.5 * dt * dt
    xn[4] = x[4] + dt * x[7] + hdt2 * aw0
    xn[5] = x[5] + dt * x[8] + hdt2 * aw1
    xn[6] = x[6] + dt * x[9] + hdt2 * aw2
    xn[7] = x[7] + dt * aw0
    xn[8] = x[8] + dt * aw1
    xn[9] = x[9] + dt * aw2
    drot_rows(w, a, b, c, a0, a1, a2, dRa)
    for i in range(3):
        for j in range(4):
            M[4 + i, j] = dRa[i, j] * hdt2         # ∂p/∂q = ½Δt² ∂(R a)/∂q
            M[7 + i, j] = dRa[i, j] * dt           # ∂v/∂q = Δt ∂(R a)/∂q
        for j in range(3):
            M[4 + i, N + 3 + j] = R[3 * i + j] * hdt2   # ∂p/∂a = ½Δt² R
            M[7 + i, N + 3 + j] = R[3 * i + j] * dt     # ∂v/∂a = Δt R


@njit
def predict_cov(Sigma, M, sg, sa, out, T):
    """Eq. 4 with Q of eq. 2: out = F Σ Fᵀ + σ_ω² B_ω B_ωᵀ + σ_a² B_a B_aᵀ; T (10, 10) is a work buffer.

    The reference forms the same sum as one product [F B] blockdiag(Σ, σ_ω² I, σ_a² I) [F B]ᵀ; here the
    structural zeros of [F B] (:func:`predict` fills only its non-constant blocks) are skipped and the result
    is symmetric by construction: equal to rounding."""
    # T = F Σ: F's q rows are [M_R 0 0], its p rows [∂p/∂q I Δt I], its v rows [∂v/∂q 0 I]
    dt = M[4, 7]
    for i in range(N):
        for j in range(N):
            v = M[i, 0] * Sigma[0, j] + M[i, 1] * Sigma[1, j] + M[i, 2] * Sigma[2, j] + M[i, 3] * Sigma[3, j]
            if i >= 4:
                v += Sigma[i, j]
                if i < 7:
                    v += dt * Sigma[i + 3, j]
            T[i, j] = v
    vg, va = sg * sg, sa * sa
    for i in range(N):
        for j in range(i, N):
            # (F Σ) Fᵀ by F's rows again; B_ω has only q rows, B_a only p, v rows
            v = T[i, 0] * M[j, 0] + T[i, 1] * M[j, 1] + T[i, 2] * M[j, 2] + T[i, 3] * M[j, 3]
            if j >= 4:
                v += T[i, j]
                if j < 7:
                    v += dt * T[i, j + 3]
            if j < 4:
                v += vg * (M[i, N] * M[j, N] + M[i, N + 1] * M[j, N + 1] + M[i, N + 2] * M[j, N + 2])
            elif i >= 4:
                v += va * (M[i, N + 3] * M[j, N + 3] + M[i, N + 4] * M[j, N + 4] + M[i, N + 5] * M[j, N + 5])
            out[i, j] = v
            out[j, i] = v
