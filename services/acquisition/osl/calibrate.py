"""The leg's calibration from a standing trial (paper §II-A; pure): encoder zeros, IMU mounting.

Standing still, with the knee at ``osl.standing_knee_deg``, the ankle at ``osl.standing_ankle_deg``
and the thigh ``osl.standing_thigh_deg`` from vertical (flexion positive), the trial gives:

* each joint's encoder zero: joint = sign · (encoder − zero), so zero = encoder − sign · joint
  (the sign is the leg's build, kept from its TOML: a standing trial cannot show it);
* the IMU's roll and pitch on the thigh (``leg.imu_rpy_deg``): the accelerometer at rest reads
  the specific force +g·up, which in the IMU frame is ``R_TIᵀ R_OTᵀ e_z`` with the thigh's
  ``R_OT = R_y(−θh)`` (the rig's convention); the yaw about gravity is not observable from it and
  is kept.

The LIDAR pose and the noise σ need motion and ground truth: ``swingsafe tune-ekf`` on a
recording with motion capture (``deploy/REAL_LEG.md``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.errors import UserError
from services.common.leg_model import rpy_matrix

G = 9.81
STILL_DEG = 0.5          # a joint that moved more than this (std) was not standing still
STILL_ACC = 0.3          # m/s²: the accelerometer's std at rest (BNO055 noise is ~0.02)


@dataclass
class StandingFit:
    knee_zero_deg: float
    ankle_zero_deg: float
    imu_rpy_deg: tuple[float, float, float]
    gravity_residual_deg: float       # angle between the measured and the fitted gravity direction
    accel_norm_m_s2: float
    gyro_bias_rad_s: tuple[float, float, float]
    samples: int


def _gravity_in_imu(rpy, thigh_deg: float) -> np.ndarray:
    th = math.radians(thigh_deg)
    c, s = math.cos(th), math.sin(th)
    r_ot = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])      # R_y(−θh)
    return rpy_matrix(rpy).T @ (r_ot.T @ np.array([0.0, 0.0, 1.0]))


def fit_imu_mounting(acc_mean, thigh_deg: float, yaw_deg: float, start=(0.0, 0.0)) -> tuple[tuple, float]:
    """Roll and pitch (deg) that put gravity where the accelerometer saw it (Gauss–Newton, 2 unknowns)."""
    g = np.asarray(acc_mean, float)
    g = g / np.linalg.norm(g)
    best = None
    for r0 in (start[0], start[0] + 90.0, start[0] - 90.0, start[0] + 180.0):     # starts around the circle
        x = np.array([r0, start[1]], float)
        for _ in range(50):
            f = _gravity_in_imu((x[0], x[1], yaw_deg), thigh_deg) - g
            J = np.empty((3, 2))
            for i in range(2):
                d = np.zeros(2)
                d[i] = 1e-4
                J[:, i] = (_gravity_in_imu((*(x + d), yaw_deg), thigh_deg) - _gravity_in_imu((*(x - d), yaw_deg), thigh_deg)) / 2e-4
            step, *_ = np.linalg.lstsq(J, -f, rcond=None)
            x = x + step
            if np.linalg.norm(step) < 1e-9:
                break
        res = float(np.linalg.norm(_gravity_in_imu((x[0], x[1], yaw_deg), thigh_deg) - g))
        if best is None or res < best[1]:
            best = (x.copy(), res)
    x, res = best
    wrap = lambda a: (a + 180.0) % 360.0 - 180.0
    return (wrap(x[0]), wrap(x[1]), yaw_deg), math.degrees(2 * math.asin(min(res / 2, 1.0)))


def fit_standing(knee_enc_rad, ankle_enc_rad, acc, gyro, cfg) -> StandingFit:
    """The fit from a standing trial's raw readings (SDK units: rad, m/s², rad/s), one row a tick."""
    k, a = np.asarray(knee_enc_rad, float), np.asarray(ankle_enc_rad, float)
    A, W = np.asarray(acc, float).reshape(-1, 3), np.asarray(gyro, float).reshape(-1, 3)
    n = len(k)
    if n < 100:
        raise UserError(f"calibrate: {n} samples is too short a standing trial (at least 0.1 s)")
    if not (np.all(np.isfinite(k)) and np.all(np.isfinite(a)) and np.all(np.isfinite(A))):
        raise UserError("calibrate: a sensor read non-finite values during the standing trial; check the wiring")
    for name, x in (("knee", k), ("ankle", a)):
        if np.degrees(np.std(x)) > STILL_DEG:
            raise UserError(f"calibrate: the {name} moved during the standing trial ({np.degrees(np.std(x)):.2f}° rms); "
                            "stand still and repeat")
    if np.max(np.std(A, axis=0)) > STILL_ACC:
        raise UserError("calibrate: the thigh moved during the standing trial (accelerometer "
                        f"{np.max(np.std(A, axis=0)):.2f} m/s² rms); stand still and repeat")
    acc_mean = A.mean(axis=0)
    norm = float(np.linalg.norm(acc_mean))
    if abs(norm - G) > 1.0:
        raise UserError(f"calibrate: the accelerometer reads {norm:.2f} m/s² at rest, not g; check the IMU's units "
                        "(it must report specific force, gravity included)")
    ks, as_ = float(cfg["osl.knee_encoder_sign"]), float(cfg["osl.ankle_encoder_sign"])
    knee_zero = math.degrees(float(np.mean(k))) - ks * float(cfg["osl.standing_knee_deg"])
    ankle_zero = math.degrees(float(np.mean(a))) - as_ * float(cfg["osl.standing_ankle_deg"])
    r0, p0, y0 = (float(v) for v in cfg["leg.imu_rpy_deg"])
    rpy, res = fit_imu_mounting(acc_mean, float(cfg["osl.standing_thigh_deg"]), y0, (r0, p0))
    return StandingFit(knee_zero, ankle_zero, rpy, res, norm, tuple(float(v) for v in W.mean(axis=0)), n)
