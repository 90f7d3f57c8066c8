"""Leg model: kinematics conventions, and analytic Jacobians against finite differences."""
import numpy as np
import pytest

from services.common.leg_model import (LegModel, LegParams, drot_vec_dq, quat_to_rot, rot_to_quat, rot_y,
                                       rpy_matrix, thigh_angle_from_rot)

rng = np.random.default_rng(0)


def random_quat():
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_standing_pose_geometry():
    m = LegModel()
    p = m.params
    pts = m.planar(0.0, 0.95, 0.0, 0.0)
    assert np.allclose(pts["knee"], [0, 0, 0.95 - p.thigh_length_m])
    assert np.allclose(pts["ankle"], [0, 0, 0.95 - p.thigh_length_m - p.shank_length_m])
    sole = 0.95 - p.thigh_length_m - p.shank_length_m - p.ankle_height_m
    assert np.allclose(pts["toe"], [p.toe_forward_m, 0, sole])
    assert np.allclose(pts["heel"], [-p.heel_back_m, 0, sole])


def test_sign_conventions():
    m = LegModel()
    flexed = m.planar(np.radians(20), 0.9, 0.0, 0.0)
    assert flexed["knee"][0] > 0, "thigh flexion puts the knee ahead of the hip"
    bent = m.planar(0.0, 0.9, np.radians(30), 0.0)
    assert bent["ankle"][0] < 0, "knee flexion swings the shank back"
    dorsi = m.planar(0.0, 0.9, 0.0, np.radians(10))
    assert dorsi["toe"][2] > dorsi["heel"][2], "dorsiflexion lifts the toe"


def test_planar_toe_height_formula():
    """The closed form that the IK bounds use agrees with the 3-D model."""
    m = LegModel()
    p = m.params
    th, zh, k, a = rng.uniform(-0.5, 0.6, 50), rng.uniform(0.8, 1.0, 50), rng.uniform(0, 1.5, 50), rng.uniform(-0.4, 0.3, 50)
    pts = m.planar(th, zh, k, a)
    phi = th - k + a
    z_toe = zh - p.thigh_length_m * np.cos(th) - p.shank_length_m * np.cos(th - k) \
        + p.toe_forward_m * np.sin(phi) - p.ankle_height_m * np.cos(phi)
    assert np.allclose(pts["toe"][:, 2], z_toe, atol=1e-12)


def test_vectorised_matches_scalar():
    m = LegModel()
    th, k, a = rng.uniform(-0.5, 0.5, 7), rng.uniform(0, 1.2, 7), rng.uniform(-0.3, 0.3, 7)
    vec = m.planar(th, 0.9, k, a)
    for i in range(7):
        one = m.planar(th[i], 0.9, k[i], a[i])
        for name in ("knee", "ankle", "heel", "toe", "imu", "lidar"):
            assert np.allclose(vec[name][i], one[name])


def test_quaternion_round_trip_and_thigh_angle():
    for _ in range(20):
        q = random_quat()
        R = quat_to_rot(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        q2 = rot_to_quat(R)
        assert np.allclose(quat_to_rot(q2), R, atol=1e-12)
    assert np.isclose(thigh_angle_from_rot(rot_y(-0.3)), 0.3)


def test_imu_state_round_trip():
    m = LegModel(LegParams(imu_rpy_deg=(3.0, -5.0, 2.0)))
    hip = np.array([0.1, 0.0, 0.9])
    R_thigh = rot_y(-0.4) @ rpy_matrix((2, 0, 1))
    q, p = m.imu_pose_from_hip(hip, R_thigh)
    a = m.forward(hip, R_thigh, 0.7, 0.1)
    b = m.forward_from_imu(q, p, 0.7, 0.1)
    for k in a:
        assert np.allclose(a[k], b[k], atol=1e-12)


def _fd(f, x, eps=1e-7):
    x = np.asarray(x, float)
    f0 = np.atleast_1d(f(x))
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        J[:, i] = (np.atleast_1d(f(x + d)) - np.atleast_1d(f(x - d))) / (2 * eps)
    return J


def test_drot_vec_dq_matches_fd():
    for _ in range(10):
        q, v = random_quat() * rng.uniform(0.8, 1.2), rng.normal(size=3)
        assert np.allclose(drot_vec_dq(q, v), _fd(lambda qq: quat_to_rot(qq) @ v, q), atol=1e-6)


@pytest.mark.parametrize("name", ["toe", "heel", "knee", "ankle", "hip", "lidar"])
def test_point_jacobian_matches_fd(name):
    m = LegModel(LegParams(imu_rpy_deg=(4.0, 8.0, -3.0)))
    for _ in range(5):
        x = np.concatenate([random_quat(), rng.normal(size=3), rng.normal(size=3)])
        k, a = rng.uniform(0, 1.2), rng.uniform(-0.3, 0.3)
        pt, J = m.point_and_jacobian(name, x[:4], x[4:7], k, a)
        fd = _fd(lambda xx: m.point_and_jacobian(name, xx[:4], xx[4:7], k, a)[0], x)
        assert np.allclose(J, fd, atol=1e-6)


def test_gravity_direction_jacobian_matches_fd():
    m = LegModel()
    for _ in range(5):
        x = np.concatenate([random_quat(), np.zeros(6)])
        h, J = m.gravity_direction(x[:4])
        assert np.allclose(h, quat_to_rot(x[:4])[2])
        assert np.allclose(J, _fd(lambda xx: m.gravity_direction(xx[:4])[0], x), atol=1e-6)


def test_lidar_length_hits_ground_and_jacobian_matches_fd():
    m = LegModel()
    hip = np.array([0.0, 0.0, 0.92])
    for th in np.radians([-15, 0, 10, 25]):
        R = rot_y(-th)
        q, p = m.imu_pose_from_hip(hip, R)
        ell, J = m.lidar_length(q, p)
        pts = m.forward(hip, R, 0.0, 0.0)
        end = pts["lidar"] + ell * pts["beam"]
        assert abs(end[2]) < 1e-12, "eq. 10: the beam ends on the ground"
        assert np.isclose(ell, m.lidar_length_world(pts["lidar"], pts["beam"]))
        x = np.concatenate([q, p, np.zeros(3)])
        assert np.allclose(J, _fd(lambda xx: m.lidar_length(xx[:4], xx[4:7])[0], x), atol=1e-5)


def test_lidar_pointing_up_is_infinite():
    m = LegModel()
    q, p = m.imu_pose_from_hip(np.array([0, 0, 0.9]), rot_y(np.pi))
    ell, J = m.lidar_length(q, p)
    assert ell == float("inf") and not J.any()
