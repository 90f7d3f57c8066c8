"""Synthetic walking data from the leg model, for the EKF tests, bench and tuning checks.

A planar walk: the hip follows a smooth path, the ankle and foot pitch are
prescribed (foot flat and pinned in stance, so the toe sits at a fixed ground
point), and the thigh and knee follow by 2-link IK.  Everything is C², so the
IMU signals (differentiated on a fine grid) are consistent with the kinematics
the EKF integrates.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.leg_model import LegModel, rot_y

G = 9.81


@dataclass
class Walk:
    t: np.ndarray            # (N,) s
    gyro: np.ndarray         # (N, 3) rad/s, IMU frame
    accel: np.ndarray        # (N, 3) m/s², IMU frame (specific force)
    lidar: np.ndarray        # (N,) m
    lidar_valid: np.ndarray  # (N,) bool
    knee: np.ndarray         # (N,) rad (measured)
    ankle: np.ndarray
    fz: np.ndarray           # (N,) N
    stance: np.ndarray       # (N,) bool, truth
    stance_index: np.ndarray # (N,) index of the current or last stance
    truth: dict              # world points (N, 3), "thigh" (N,), "q" (N, 4), "anchor" (K, 3) toe of each stance
    model: LegModel


def make_walk(strides: int = 6, seed: int = 0, *, noise: bool = True, v_walk: float = 0.6,
              t_stance: float = 0.55, t_swing: float = 0.40, hip_h: float = 0.92, clearance: float = 0.08,
              foot_pitch_deg: float = 15.0, gyro_sigma: float = 0.0087, accel_sigma: float = 0.08,
              lidar_sigma: float = 0.002, enc_sigma_deg: float = 0.02, gyro_bias: float = 0.0035,
              accel_bias: float = 0.02, model: LegModel | None = None,
              truth_model: LegModel | None = None, dt: float = 1e-3) -> Walk:
    """A walk of ``strides`` strides that starts and ends in stance (t = 0 is a stance onset).

    The ankle path and the foot pitch are prescribed (pinned flat in stance; a
    rest-to-rest quintic forward, lifted by ``clearance`` and pitched toe-up by
    a C² bump in swing); the thigh and knee follow by 2-link IK from the hip.
    """
    model = model or LegModel()
    tm = truth_model or model          # the rig's true mounting may differ from the EKF's model
    p = tm.params
    rng = np.random.default_rng(seed)
    Tst = t_stance + t_swing
    Lt, Ls = p.thigh_length_m, p.shank_length_m
    T_end = strides * Tst + t_stance
    fine = 4
    tf = np.arange(0.0, T_end + 1e-9, dt / fine)
    w = 4 * np.pi / Tst                # two hip oscillations per stride, highest at this leg's mid-stance
    hx = v_walk * tf + 0.01 * np.sin(w * tf)
    hz = hip_h + 0.012 * np.cos(w * (tf - t_stance / 2))
    anchors_x = np.array([v_walk * (k * Tst + t_stance / 2) for k in range(strides + 1)])   # ankle x per stance

    k_of_t = np.minimum((tf // Tst).astype(int), strides)
    tau_st = tf - k_of_t * Tst
    stance = tau_st < t_stance - 1e-12
    stance |= k_of_t == strides
    sw = ~stance
    tau = np.where(sw, (tau_st - t_stance) / t_swing, 0.0)
    mj = tau ** 3 * (10 - 15 * tau + 6 * tau * tau)          # rest-to-rest quintic
    bump = 64 * tau ** 3 * (1 - tau) ** 3                      # C² bump, 1 at mid swing
    ax = anchors_x[k_of_t] + np.where(sw, mj * (anchors_x[np.minimum(k_of_t + 1, strides)] - anchors_x[k_of_t]), 0.0)
    az = p.ankle_height_m + clearance * bump
    phi = math.radians(foot_pitch_deg) * bump

    dx, dz = ax - hx, az - hz
    D2 = dx * dx + dz * dz
    ck = (D2 - Lt * Lt - Ls * Ls) / (2 * Lt * Ls)
    assert np.all(ck <= 1.0), "synthetic walk: ankle out of reach"
    kn = np.arccos(ck)
    th = np.arctan2(dx, -dz) + np.arctan2(Ls * np.sin(kn), Lt + Ls * np.cos(kn))
    an = phi - th + kn

    hipw = np.stack([hx, np.zeros_like(hx), hz], axis=1)
    R_th = rot_y(-th)
    pts = tm.forward(hipw, R_th, kn, an)
    assert np.allclose(pts["ankle"][:, [0, 2]], np.stack([ax, az], 1), atol=1e-9)
    p_imu = pts["imu"]
    acc_w = np.gradient(np.gradient(p_imu, dt / fine, axis=0), dt / fine, axis=0)
    thd = np.gradient(th, dt / fine)
    R_OI = R_th @ tm.R_TI
    om_w = np.stack([np.zeros_like(thd), -thd, np.zeros_like(thd)], axis=1)
    gyro = np.einsum("nji,nj->ni", R_OI, om_w)
    sf = acc_w + np.array([0.0, 0.0, G])
    accel = np.einsum("nji,nj->ni", R_OI, sf)
    lid = tm.lidar_length_world(pts["lidar"], pts["beam"])

    sl = slice(None, None, fine)
    n = tf[sl].size
    t = tf[sl]
    truth = {k: v[sl] for k, v in pts.items()}
    truth["thigh"] = th[sl]
    truth["knee_true"] = kn[sl]
    truth["ankle_true"] = an[sl]
    truth["q"] = np.array([tm.imu_pose_from_hip(hipw[i], R_th[i])[0] for i in range(0, tf.size, fine)])
    truth["anchor"] = np.stack([anchors_x + p.toe_forward_m, 0 * anchors_x, 0 * anchors_x], 1)
    heel_toe_min = min(pts["toe"][:, 2].min(), pts["heel"][:, 2].min())
    assert heel_toe_min > -1e-9, f"synthetic walk penetrates the ground by {-heel_toe_min:.4f} m"

    def nz(x, s, bias=0.0):
        if not noise:
            return x
        return x + rng.normal(0.0, s, x.shape) + rng.normal(0.0, bias, x.shape[-1]) if bias else \
            x + rng.normal(0.0, s, x.shape)

    st = stance[sl]
    return Walk(t=t, gyro=nz(gyro[sl], gyro_sigma, gyro_bias), accel=nz(accel[sl], accel_sigma, accel_bias),
                lidar=nz(lid[sl], lidar_sigma), lidar_valid=np.ones(n, bool),
                knee=nz(kn[sl], math.radians(enc_sigma_deg)), ankle=nz(an[sl], math.radians(enc_sigma_deg)),
                fz=np.where(st, 700.0, 0.0) + (rng.normal(0, 3.0, n) if noise else 0.0),
                stance=st, stance_index=k_of_t[sl], truth=truth, model=model)


def run_ekf(ekf, w: Walk, *, use_lidar: bool | None = None, stance_from_load: bool = True, start: int = 0,
            stop: int | None = None):
    """Run a LegEKF over a Walk; returns dict of arrays (points in the EKF's step frame)."""
    from services.estimation.ekf import StanceDetector

    if use_lidar is not None:
        ekf.set_params(ekf.params.replace(use_lidar=use_lidar))
    det = StanceDetector()
    stop = w.t.size if stop is None else stop
    out = {k: [] for k in ("heel", "toe", "hip", "knee", "ankle", "q", "p", "thigh", "toe_active", "stance")}
    for i in range(start, stop):
        st = det.update(w.fz[i]) if stance_from_load else bool(w.stance[i])
        e = ekf.step(w.t[i], w.gyro[i], w.accel[i], w.knee[i], w.ankle[i], w.lidar[i], bool(w.lidar_valid[i]), st)
        for k in ("heel", "toe", "hip", "knee", "ankle"):
            out[k].append(e.points[k])
        out["q"].append(e.q)
        out["p"].append(e.p)
        out["thigh"].append(e.thigh_angle)
        out["toe_active"].append(e.toe_active)
        out["stance"].append(e.stance)
    return {k: np.array(v) for k, v in out.items()}


def swing_rmse_mm(w: Walk, est: dict, start: int = 0) -> float:
    """Heel/toe RMSE in swing, truth re-expressed in the true step frame of the preceding stance."""
    n = est["toe"].shape[0]
    idx = np.arange(start, start + n)
    swing = ~w.stance[idx] & (w.stance_index[idx] >= 0)
    errs = []
    for name in ("heel", "toe"):
        tru = w.truth[name][idx] - w.truth["anchor"][w.stance_index[idx]] * np.array([1, 1, 0])
        errs.append(np.sum((est[name] - tru) ** 2, axis=1)[swing])
    return float(np.sqrt(np.mean(np.concatenate(errs))) * 1000.0)
