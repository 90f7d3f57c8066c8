"""Leg model: kinematics conventions, and analytic Jacobians against finite differences."""
import numpy as np
import pytest

from services.common.leg_model import (LegModel, LegParams, drot_vec_dq, drot_vec_dq_rows, drot_vec_dq_z,
                                       gravity_direction_rows, quat_to_rot, quat_to_rot9, rot9_apply, rot_to_quat,
                                       rot_y, rpy_matrix, thigh_angle_from_rot)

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


# ---------------------------------------------------------------- the scalar fast path (the EKF's 1 kHz kinematics)

FAST_MODELS = [LegModel(), LegModel(LegParams(imu_rpy_deg=(3.0, -8.0, 2.0), imu_offset_m=(0.04, 0.01, -0.12),
                                              lidar_rpy_deg=(1.0, -20.0, 0.5), lidar_offset_m=(0.08, 0.01, -0.28)))]


@pytest.mark.parametrize("model", FAST_MODELS)
def test_scalar_fast_path_equals_the_vectorised_model(model):
    """One source of truth: every scalar formula equals its vectorised twin (FK and Jacobians) to 1e-12."""
    g = np.random.default_rng(30)
    for _ in range(50):
        q = g.normal(size=4)
        q *= g.uniform(0.9, 1.1) / np.linalg.norm(q)      # homogeneous R(q): also off the unit sphere
        v = g.normal(size=3)
        R9 = quat_to_rot9(q.tolist())
        np.testing.assert_allclose(np.reshape(R9, (3, 3)), quat_to_rot(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(rot9_apply(R9, v.tolist()), quat_to_rot(q) @ v, rtol=0, atol=1e-12)
        J = drot_vec_dq(q, v)
        np.testing.assert_allclose(np.array(drot_vec_dq_rows(q.tolist(), v.tolist())), J, rtol=0, atol=1e-12)
        np.testing.assert_allclose(drot_vec_dq_z(q.tolist(), v.tolist()), J[2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(gravity_direction_rows(q.tolist())), model.gravity_direction(q)[1][:, :4],
                                   rtol=0, atol=1e-12)
        # forward kinematics of every point: c(θk, θa) and p + R c, with the Jacobian of eqs. 12, 18-20
        knee, ankle = g.uniform(-0.1, 1.6), g.uniform(-0.5, 0.4)
        pts = model.imu_frame_points_fast(knee, ankle)
        assert set(pts) == {"knee", "ankle", "heel", "toe"}
        p_imu = g.normal(size=3)
        for name, c in pts.items():
            np.testing.assert_allclose(c, model.imu_frame_point(name, knee, ankle), rtol=0, atol=1e-12)
            w = rot9_apply(R9, c)
            pt, Jp = model.point_and_jacobian(name, q, p_imu, knee, ankle)
            np.testing.assert_allclose(np.add(w, p_imu), pt, rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.array(drot_vec_dq_rows(q.tolist(), c)), Jp[:, :4], rtol=0, atol=1e-12)
        local = model.thigh_frame_points(knee, ankle)
        for name in pts:      # back in the thigh frame: R_TI c + r_I
            np.testing.assert_allclose(model.R_TI @ np.array(pts[name]) + model.r_I, local[name], rtol=0, atol=1e-12)
        for name, c in (("hip", model.hip_in_imu3), ("lidar", model.lidar_in_imu3)):
            np.testing.assert_allclose(c, model.imu_frame_point(name, knee, ankle), rtol=0, atol=1e-12)
        # the whole world-frame forward kinematics from the EKF state
        qu = q / np.linalg.norm(q)
        Ru = quat_to_rot9(qu.tolist())
        fw = model.forward_from_imu(qu[None], p_imu[None], np.array([knee]), np.array([ankle]))
        for name, c in list(pts.items()) + [("hip", model.hip_in_imu3), ("lidar", model.lidar_in_imu3)]:
            np.testing.assert_allclose(np.add(rot9_apply(Ru, c), p_imu), fw[name][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(rot9_apply(Ru, model.beam_in_imu3), fw["beam"][0], rtol=0, atol=1e-12)
        th = float(thigh_angle_from_rot(quat_to_rot(qu) @ model.R_TI.T))
        assert model.thigh_angle_fast(Ru) == pytest.approx(th, abs=1e-12)
        # eq. 10: beam length and its Jacobian, with the beam pointing down
        qd = rot_to_quat(rpy_matrix((g.uniform(-10, 10), g.uniform(-30, 30), g.uniform(-5, 5))) @ model.R_TI)
        qd = qd * g.uniform(0.95, 1.05)
        pd = np.array([0.1, 0.02, g.uniform(0.5, 0.9)])
        ell_ref, J_ref = model.lidar_length(qd, pd)
        ell, dq, dpz = model.lidar_length_fast(qd.tolist(), quat_to_rot9(qd.tolist()), float(pd[2]))
        assert ell == pytest.approx(ell_ref, abs=1e-12) and dpz == pytest.approx(J_ref[6], abs=1e-12)
        np.testing.assert_allclose(dq, J_ref[:4], rtol=0, atol=1e-12)
    # and a beam pointing up: no length, as the vectorised form says
    qu = rot_to_quat(rot_y(np.pi) @ model.R_TI)
    ell, dq, _ = model.lidar_length_fast(qu.tolist(), quat_to_rot9(qu.tolist()), 0.9)
    assert ell == float("inf") == model.lidar_length(qu, np.array([0.0, 0.0, 0.9]))[0] and dq is None


def test_scalar_fast_path_follows_the_parameters():
    """A changed leg (lengths, mountings) moves the fast path with it: nothing is cached from the defaults."""
    m = LegModel(LegParams(thigh_length_m=0.40, shank_length_m=0.45, toe_forward_m=0.2, heel_back_m=0.05,
                           ankle_height_m=0.07, imu_rpy_deg=(0.0, 10.0, 0.0)))
    for name, c in m.imu_frame_points_fast(0.5, 0.2).items():
        np.testing.assert_allclose(c, m.imu_frame_point(name, 0.5, 0.2), rtol=0, atol=1e-12)
    assert not np.allclose(m.imu_frame_points_fast(0.5, 0.2)["toe"], LegModel().imu_frame_points_fast(0.5, 0.2)["toe"])


@pytest.mark.parametrize("seed", range(4))
def test_world_points_fast_is_forward_from_imu(seed):
    rng = np.random.default_rng(seed)
    m = LegModel(LegParams(imu_rpy_deg=(2.0, -3.0, 1.0), lidar_rpy_deg=(0.0, -12.0, 4.0)))
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    p = rng.normal(size=3)
    knee, ankle = rng.uniform(0.0, 1.5), rng.uniform(-0.5, 0.4)
    from services.common.leg_model import quat_to_rot9
    got = m.world_points_fast(quat_to_rot9(q.tolist()), p.tolist(), m.imu_frame_points_fast(knee, ankle))
    want = m.forward_from_imu(q[None], p[None], np.array([knee]), np.array([ankle]))
    for k in ("hip", "knee", "ankle", "heel", "toe", "lidar", "imu"):
        np.testing.assert_allclose(got[k], want[k][0], atol=1e-12, err_msg=k)


@pytest.mark.parametrize("thigh", [-0.4, 0.0, 0.3, 1.1])
def test_sagittal_fast_is_forward_of_the_planar_leg(thigh):
    m = LegModel()
    hip = (0.3, -0.01, 0.9)
    want = m.planar(np.array([thigh]), hip[2], np.array([0.2]), np.array([0.1]), hip_x=hip[0])
    c, s = np.cos(thigh), np.sin(thigh)
    np.testing.assert_allclose(m.sagittal_fast(c, s, m.r_I3, (hip[0], 0.0, hip[2])), want["imu"][0], atol=1e-12)
    np.testing.assert_allclose(m.sagittal_fast(c, s, m.r_L3, (hip[0], 0.0, hip[2])), want["lidar"][0], atol=1e-12)
    np.testing.assert_allclose(m.sagittal_fast(c, s, m.beam_thigh3), want["beam"][0], atol=1e-12)
