"""Scalar fast path of the leg model's per-step quantities, for the 1 kHz EKF.

:mod:`services.common.leg_model` is the definition of the kinematics; its
vectorised numpy functions cost 15–100 µs per call on 3-vectors, which alone
would exceed the 150 µs step budget.  This module evaluates *the same*
formulas with Python floats: ``quat_to_rot`` (homogeneous form),
``drot_vec_dq``, ``gravity_direction`` (eq. 8), ``lidar_length`` (eq. 10) and
``thigh_frame_points`` / ``imu_frame_point``.  ``tests/estimation/
test_fastkin.py`` checks every function against the leg model to 1e-12, so a
change there that is not mirrored here fails the tests.
"""
from __future__ import annotations

import math

from services.common.leg_model import LegModel


def rot(q):
    """R(q) of ``leg_model.quat_to_rot`` as a row-major 9-tuple."""
    w, x, y, z = q
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    return (ww + xx - yy - zz, 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), ww - xx + yy - zz, 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), ww - xx - yy + zz)


def matvec(R, c):
    return (R[0] * c[0] + R[1] * c[1] + R[2] * c[2],
            R[3] * c[0] + R[4] * c[1] + R[5] * c[2],
            R[6] * c[0] + R[7] * c[1] + R[8] * c[2])


def drot(q, v):
    """∂(R(q) v)/∂q of ``leg_model.drot_vec_dq`` as three 4-lists (rows x, y, z)."""
    w, a, b, c = q
    v0, v1, v2 = v
    uv = a * v0 + b * v1 + c * v2
    # column w: 2 (w v + u × v)
    cw0 = 2 * (w * v0 + b * v2 - c * v1)
    cw1 = 2 * (w * v1 + c * v0 - a * v2)
    cw2 = 2 * (w * v2 + a * v1 - b * v0)
    # columns u: −2 v uᵀ + 2 (u·v) I + 2 u vᵀ − 2 w [v]×
    return ([cw0, 2 * (-v0 * a + uv + a * v0), 2 * (-v0 * b + a * v1 + w * v2), 2 * (-v0 * c + a * v2 - w * v1)],
            [cw1, 2 * (-v1 * a + b * v0 - w * v2), 2 * (-v1 * b + uv + b * v1), 2 * (-v1 * c + b * v2 + w * v0)],
            [cw2, 2 * (-v2 * a + c * v0 + w * v1), 2 * (-v2 * b + c * v1 - w * v0), 2 * (-v2 * c + uv + c * v2)])


def gravity_jac(q):
    """∂(third row of R)/∂q of ``leg_model.gravity_direction`` (eq. 8), three 4-lists."""
    w, x, y, z = q
    return ([-2 * y, 2 * z, -2 * w, 2 * x], [2 * x, 2 * w, 2 * z, 2 * y], [2 * w, -2 * x, -2 * y, 2 * z])


class FastLeg:
    """Per-step kinematics of one :class:`LegModel`, with its constants unpacked to floats."""

    def __init__(self, model: LegModel):
        self.model = model
        p = model.params
        self.Lt, self.Ls = p.thigh_length_m, p.shank_length_m
        self.ah, self.hb, self.tf = p.ankle_height_m, p.heel_back_m, p.toe_forward_m
        self.RTIt = tuple(float(v) for v in model.R_TI.T.ravel())
        self.RTI = tuple(float(v) for v in model.R_TI.ravel())
        self.rI = tuple(float(v) for v in model.r_I)
        self.lid = tuple(float(v) for v in model.lidar_in_imu)
        self.beam = tuple(float(v) for v in model.beam_in_imu)
        self.hip = tuple(float(v) for v in model.hip_in_imu)
        self.thigh_x = tuple(float(v) for v in model.R_TI.T[:, 0])   # thigh x axis in IMU coordinates
        self.femur = tuple(float(v) for v in -model.R_TI.T[:, 2])    # hip → knee direction, IMU coordinates

    def points(self, knee: float, ankle: float):
        """IMU-frame offsets c of knee, ankle, heel, toe (``LegModel.imu_frame_point``)."""
        sk, ck = math.sin(knee), math.cos(knee)
        f = knee - ankle                       # foot rotation in the thigh: R_y(θk) R_y(−θa)
        sf, cf = math.sin(f), math.cos(f)
        K = (0.0, 0.0, -self.Lt)
        A = (-self.Ls * sk, 0.0, -self.Lt - self.Ls * ck)
        T = (A[0] + cf * self.tf - sf * self.ah, 0.0, A[2] - sf * self.tf - cf * self.ah)
        L = (A[0] - cf * self.hb - sf * self.ah, 0.0, A[2] + sf * self.hb - cf * self.ah)
        rI, Rt = self.rI, self.RTIt
        out = {}
        for name, v in (("knee", K), ("ankle", A), ("heel", L), ("toe", T)):
            out[name] = matvec(Rt, (v[0] - rI[0], v[1] - rI[1], v[2] - rI[2]))
        return out

    def lidar(self, q, R, p_z: float):
        """ℓ of eq. 10 and ∂ℓ/∂q (4-list), ∂ℓ/∂p_z; ``inf`` when the beam does not point down."""
        lid, d = self.lid, self.beam
        lid0_z = p_z + R[6] * lid[0] + R[7] * lid[1] + R[8] * lid[2]
        d_z = R[6] * d[0] + R[7] * d[1] + R[8] * d[2]
        if d_z >= -1e-6:
            return math.inf, None, 0.0
        ell = -lid0_z / d_z
        dl = drot(q, lid)[2]
        dd = drot(q, d)[2]
        k = lid0_z / (d_z * d_z)
        return ell, [-dl[i] / d_z + k * dd[i] for i in range(4)], -1.0 / d_z
