"""The EKF's fast kinematics agree with the leg model, and every Jacobian (F, ∂f/∂u, h1–h3, constraints)
agrees with finite differences."""
import math

import numpy as np
import pytest

from services.common.leg_model import (LegModel, LegParams, drot_vec_dq, quat_to_rot, rot_to_quat, rpy_matrix,
                                       thigh_angle_from_rot)
from services.common.leg_model import quat_to_rot9
from services.estimation.ekf import (EKFParams, LegEKF, dynamics, quat_exp, quat_exp_jacobian, quat_left,
                                     quat_right)

MODELS = [LegModel(), LegModel(LegParams(imu_rpy_deg=(3.0, -8.0, 2.0), imu_offset_m=(0.04, 0.01, -0.12),
                                         lidar_rpy_deg=(1.0, -20.0, 0.5)))]


def _rand_q(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _fd(f, x, eps=1e-7):
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((np.asarray(f(x + d), float) - np.asarray(f(x - d), float)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_ekf_uses_the_leg_models_scalar_fast_path():
    """One source of truth: the EKF's per-step points are the leg model's (no private copy of the formulas)."""
    model = MODELS[1]
    ekf = LegEKF(model)
    ekf.reset(q=rot_to_quat(rpy_matrix((0.0, 12.0, 0.0)) @ model.R_TI), p=[0.0, 0.0, 0.8], knee=0.3, ankle=0.1)
    e = ekf.step(0.0, [0.0, 0.0, 0.0], list(quat_to_rot(ekf.x[:4]).T @ [0, 0, 9.81]), 0.3, 0.1, None, False, False)
    fw = model.forward_from_imu(e.q[None], e.p[None], np.array([0.3]), np.array([0.1]))
    for name in ("hip", "knee", "ankle", "heel", "toe", "lidar", "imu"):
        np.testing.assert_allclose(e.points[name], fw[name][0], rtol=0, atol=1e-12)


def test_thigh_angle_output_matches_leg_model():
    model = MODELS[1]
    ekf = LegEKF(model)
    q = rot_to_quat(rpy_matrix((0.0, 17.0, 0.0)) @ model.R_TI)
    ekf.reset(q=q, p=[0.0, 0.0, 0.8], knee=0.2, ankle=0.0)
    est = ekf._estimate(0.0, ekf.model.imu_frame_points_fast(0.2, 0.0), False, False, 0.2, 0.0)
    ref = thigh_angle_from_rot(quat_to_rot(q) @ model.R_TI.T)
    assert est.thigh_angle == pytest.approx(float(ref), abs=1e-12)
    pts = model.forward_from_imu(q[None], np.array([[0.0, 0.0, 0.8]]), np.array([0.2]), np.array([0.0]))
    for name in ("hip", "knee", "ankle", "heel", "toe", "lidar"):
        np.testing.assert_allclose(est.points[name], pts[name][0], atol=1e-12)


def test_quaternion_exponential_integrates_a_constant_rate_exactly():
    w = np.array([0.3, -1.2, 2.0])
    q = np.array([1.0, 0.0, 0.0, 0.0])
    x = np.zeros(10)
    x[:4] = q
    for _ in range(1000):
        x, _, _ = dynamics(x, w, np.array([0.0, 0.0, 9.81]), 1e-3)
    ang = np.linalg.norm(w) * 1.0
    axis = w / np.linalg.norm(w)
    q_ref = np.concatenate(([math.cos(ang / 2)], math.sin(ang / 2) * axis))
    np.testing.assert_allclose(x[:4], q_ref, atol=1e-12)


def test_quaternion_helpers():
    rng = np.random.default_rng(1)
    for phi in (np.array([1e-9, 0, 0]), np.array([2e-5, -1e-5, 3e-6]), np.array([0.3, -0.2, 0.5])):
        np.testing.assert_allclose(quat_exp_jacobian(phi), _fd(lambda p: quat_exp(p), phi, 1e-8), atol=1e-7)
    a, b = _rand_q(rng), _rand_q(rng)
    Ra, Rb = quat_to_rot(a), quat_to_rot(b)
    ab = np.array(quat_left(a)) @ b
    np.testing.assert_allclose(ab, np.array(quat_right(b)) @ a, atol=1e-14)
    np.testing.assert_allclose(quat_to_rot(ab), Ra @ Rb, atol=1e-12)   # Hamilton: R(a ⊗ b) = R(a) R(b)


def test_dynamics_jacobians_against_finite_differences():
    rng = np.random.default_rng(2)
    for _ in range(5):
        x = np.concatenate((_rand_q(rng), rng.normal(size=3), rng.normal(size=3)))
        gyro, accel = rng.normal(size=3) * 3, rng.normal(size=3) * 5 + [0, 0, 9.81]
        dt = 1e-3
        _, F, B = dynamics(x, gyro, accel, dt)
        np.testing.assert_allclose(F, _fd(lambda xx: dynamics(xx, gyro, accel, dt)[0], x), atol=1e-8)
        u = np.concatenate((gyro, accel))
        np.testing.assert_allclose(B, _fd(lambda uu: dynamics(x, uu[:3], uu[3:], dt)[0], u, 1e-5), atol=1e-10)


def test_predict_fast_path_equals_eqs_1_2_4():
    """The step's prediction: f(x, u) of eq. 1 (dynamics) and Σ⁻ = F Σ Fᵀ + ∂f/∂u diag(σ_ω², σ_a²) ∂f/∂uᵀ
    (eqs. 2, 4) with F and ∂f/∂u from finite differences, not from the code under test."""
    rng = np.random.default_rng(3)
    ekf = LegEKF()
    for sg, sa, dt in ((0.054, 0.15, 1e-3), (5.4, 15.0, 1e-3), (0.054, 0.15, 2e-3), (0.054, 0.15, 1e-3)):
        # (the saturated noise, a changed Δt, and back: the buffers follow)
        x = np.concatenate((_rand_q(rng), rng.normal(size=3), rng.normal(size=3)))
        ekf.x = x
        A = rng.normal(size=(10, 10))
        ekf.Sigma = A @ A.T
        gyro, accel = list(rng.normal(size=3) * 3), list(rng.normal(size=3) + [0, 0, 9.81])
        xn = ekf._predict(gyro, accel, dt, 9.81)
        xr, _, _ = dynamics(x, gyro, accel, dt)
        np.testing.assert_allclose(xn, xr, atol=1e-15)
        F = _fd(lambda xx: dynamics(xx, gyro, accel, dt)[0], x)
        u = np.concatenate((gyro, accel))
        B = _fd(lambda uu: dynamics(x, uu[:3], uu[3:], dt)[0], u, 1e-5)
        ref = F @ ekf.Sigma @ F.T + B @ np.diag([sg ** 2] * 3 + [sa ** 2] * 3) @ B.T
        np.testing.assert_allclose(ekf._predict_cov(sg, sa), ref, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("model", MODELS)
def test_observation_jacobians_against_finite_differences(model):
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = rot_to_quat(rpy_matrix((rng.uniform(-5, 5), rng.uniform(-30, 30), 0.0)) @ model.R_TI)
        q = q * rng.uniform(0.95, 1.05)
        p = np.array([0.05, 0.01, 0.7])
        x = np.concatenate((q, p, [0.1, 0.0, -0.2]))
        h1, H1 = model.gravity_direction(q)                                          # eq. 8
        np.testing.assert_allclose(H1, _fd(lambda xx: model.gravity_direction(xx[:4])[0], x), atol=1e-8)
        _, H2 = model.lidar_length(q, p)                                             # eq. 10
        np.testing.assert_allclose(H2, _fd(lambda xx: model.lidar_length(xx[:4], xx[4:7])[0], x), atol=1e-7)
        knee, ankle = 0.4, -0.1
        _, H3 = model.point_and_jacobian("toe", q, p, knee, ankle)                  # eq. 12
        np.testing.assert_allclose(
            H3, _fd(lambda xx: model.point_and_jacobian("toe", xx[:4], xx[4:7], knee, ankle)[0], x), atol=1e-8)


@pytest.mark.parametrize("toe_xy", [False, True])
@pytest.mark.parametrize("model", MODELS)
def test_constraint_jacobians_against_finite_differences(model, toe_xy):
    rng = np.random.default_rng(5)
    ekf = LegEKF(model)
    c = ekf.model.imu_frame_points_fast(0.5, 0.1)
    cons = ekf.constraints(c["toe"], c["heel"], toe_xy)
    for _ in range(5):
        q = rot_to_quat(rpy_matrix((rng.uniform(-5, 5), rng.uniform(-30, 30), rng.uniform(-5, 5))))
        x = np.concatenate((q * 1.01, [0.05, 0.01, 0.7], [0.0, 0.0, 0.0]))
        g, J, n_eq = cons(x)
        assert n_eq == (4 if toe_xy else 2) and len(g) == n_eq + 2
        np.testing.assert_allclose(J, _fd(lambda xx: np.array(cons(xx)[0]), x), atol=1e-7)


def test_yaw_constraint_is_eq17_for_the_default_mounting():
    ekf = LegEKF()
    c = ekf.model.imu_frame_points_fast(0.0, 0.0)
    cons = ekf.constraints(c["toe"], c["heel"], False)
    rng = np.random.default_rng(6)
    for _ in range(10):
        q1, q2, q3, q4 = _rand_q(rng)
        g, _, _ = cons(np.array([q1, q2, q3, q4, 0, 0, 0.8, 0, 0, 0]))
        assert g[1] == pytest.approx(math.atan2(2 * (q1 * q4 + q2 * q3), 1 - 2 * (q3 ** 2 + q4 ** 2)), abs=1e-12)


def test_params_from_config_round_trip():
    from services.common.config import Config
    from services.estimation.ekf import ekf_leg_params

    cfg = Config({"ekf.sigma_gyro_rps": 0.05, "ekf.use_lidar": False, "ekf.lidar_rpy_corr_deg": [0.0, 2.0, 0.0]})
    p = EKFParams.from_config(cfg)
    assert p.sigma_gyro == 0.05 and p.use_lidar is False
    lp = ekf_leg_params(cfg)
    assert lp.lidar_rpy_deg[1] == pytest.approx(LegParams().lidar_rpy_deg[1] + 2.0)
