"""LegEKF behaviour: a static IMU holds still, robustness to bad inputs, accuracy on a synthetic walk."""
import copy
import math

import numpy as np
import pytest

from services.common.leg_model import LegModel, quat_to_rot, rot_to_quat, rot_y
from services.estimation.ekf import EKFParams, LegEKF, StanceDetector
from services.estimation.synthetic import make_walk, run_ekf, swing_rmse_mm

G = 9.81


@pytest.fixture(scope="module")
def walk():
    return make_walk(5, seed=7)


def _standing(ekf, n, rng, thigh=math.radians(3.0), knee=0.05, ankle=0.0, stance=True, gyro_bias=0.0,
              lidar=True, t0=0.0):
    """Feed n samples of a leg standing still (toe on the ground) with sensor noise."""
    model = ekf.model
    R_thigh = rot_y(-thigh)
    R_OI = R_thigh @ model.R_TI
    sf = R_OI.T @ np.array([0.0, 0.0, G])
    hip = np.array([0.0, 0.0, 0.0])
    pts = model.forward(hip[None], R_thigh[None], np.array([knee]), np.array([ankle]))
    hip = -pts["toe"][0] * [1, 1, 1]        # toe at the origin
    pts = model.forward(hip[None], R_thigh[None], np.array([knee]), np.array([ankle]))
    ell = float(model.lidar_length_world(pts["lidar"], pts["beam"])[0])
    est = None
    for i in range(n):
        est = ekf.step(t0 + i * 1e-3, rng.normal(0, 0.0087, 3) + gyro_bias, sf + rng.normal(0, 0.08, 3),
                       knee + rng.normal(0, 3e-4), ankle + rng.normal(0, 3e-4),
                       ell + rng.normal(0, 0.002) if lidar else None, True, stance)
    return est, pts


def test_static_imu_holds_still_without_drift():
    rng = np.random.default_rng(0)
    ekf = LegEKF()
    est0, pts = _standing(ekf, 500, rng)
    est1, _ = _standing(ekf, 3000, rng, t0=0.5)             # 3 s more
    for name in ("hip", "knee", "ankle", "heel", "toe"):
        assert np.max(np.abs(np.asarray(est1.points[name]) - pts[name][0])) < 3e-3, name
    assert abs(est1.thigh_angle - math.radians(3.0)) < math.radians(0.2)
    assert np.max(np.abs(np.asarray(est1.points["hip"]) - np.asarray(est0.points["hip"]))) < 2e-3
    assert np.linalg.norm(est1.v) < 0.01
    assert ekf.counters["divergences"] == 0


def test_static_imu_in_swing_holds_height_with_the_lidar():
    """No stance pseudo-measurement: the LIDAR alone keeps the height from drifting away."""
    rng = np.random.default_rng(1)
    ekf = LegEKF()
    _, pts = _standing(ekf, 300, rng)
    est, _ = _standing(ekf, 1500, rng, stance=False, t0=0.5)
    assert abs(est.hip_height - pts["hip"][0][2]) < 3e-3
    assert abs(est.thigh_angle - math.radians(3.0)) < math.radians(0.3)


def test_stance_detector_hysteresis():
    d = StanceDetector(on_n=80, off_n=30)
    seq = [0, 50, 90, 60, 35, 31, 29, 50, 79, 81, float("nan"), 10]
    out = [d.update(f) for f in seq]
    assert out == [False, False, True, True, True, True, False, False, False, True, True, False]
    assert StanceDetector(80, 30).update(-500.0) is True          # |F_z|: the sign convention does not matter


# ---------------------------------------------------------------- robustness

def test_non_finite_imu_is_rejected_and_the_filter_coasts(walk):
    ekf = LegEKF()
    run_ekf(ekf, walk, stop=1500)
    x_before = ekf.x.copy()
    w = walk
    for i in range(1500, 1510):
        gyro = [math.nan, 0.0, 0.0] if i % 2 else w.gyro[i]
        accel = w.accel[i] if i % 2 else [0.0, math.inf, 0.0]
        e = ekf.step(w.t[i], gyro, accel, w.knee[i], w.ankle[i], w.lidar[i], True, bool(w.stance[i]))
        assert np.all(np.isfinite(e.p)) and np.all(np.isfinite(e.q)) and np.all(np.isfinite(e.cov_diag))
    assert ekf.counters["imu_rejected"] == 10
    assert np.linalg.norm(ekf.x[4:7] - x_before[4:7]) < 0.05
    assert ekf.counters["divergences"] == 0


def test_bad_lidar_and_joint_samples_are_rejected_before_the_update(walk):
    ekf = LegEKF()
    run_ekf(ekf, walk, stop=1200)
    w = walk
    i = 1200
    c0 = dict(ekf.counters)
    for r in (math.nan, math.inf, -1.0, 0.01, 50.0):
        e = ekf.step(w.t[i], w.gyro[i], w.accel[i], w.knee[i], w.ankle[i], r, True, bool(w.stance[i]))
        assert not e.lidar_used
        i += 1
    assert ekf.counters["lidar_rejected"] - c0["lidar_rejected"] == 5
    e = ekf.step(w.t[i], w.gyro[i], w.accel[i], math.nan, 9.0, w.lidar[i], True, bool(w.stance[i]))
    assert ekf.counters["joints_rejected"] == 1
    assert e.knee == pytest.approx(ekf.knee) and math.isfinite(e.knee)


def test_lidar_dropout_skips_the_update(walk):
    ekf = LegEKF()
    run_ekf(ekf, walk, stop=1000)
    w = walk
    e = ekf.step(w.t[1000], w.gyro[1000], w.accel[1000], w.knee[1000], w.ankle[1000], math.nan, False, False)
    assert not e.lidar_used and ekf.counters["lidar_invalid"] == 1
    e = ekf.step(w.t[1001], w.gyro[1001], w.accel[1001], w.knee[1001], w.ankle[1001], None, True, False)
    assert not e.lidar_used                                    # a missing sample is skipped too
    e = ekf.step(w.t[1002], w.gyro[1002], w.accel[1002], w.knee[1002], w.ankle[1002], w.lidar[1002], True, False)
    assert e.lidar_used


def test_lidar_outlier_is_gated_by_mahalanobis_distance(walk):
    ekf = LegEKF()
    run_ekf(ekf, walk, stop=1000)
    w = walk
    p_before = ekf.x[6]
    # an obstacle under the beam: 30 cm shorter than the ground
    e = ekf.step(w.t[1000], w.gyro[1000], w.accel[1000], w.knee[1000], w.ankle[1000], w.lidar[1000] - 0.3, True,
                 bool(w.stance[1000]))
    assert not e.lidar_used and ekf.counters["lidar_gated"] == 1
    assert abs(ekf.x[6] - p_before) < 0.01


def test_imu_saturation_is_flagged(walk):
    ekf = LegEKF()
    run_ekf(ekf, walk, stop=1000)
    w = walk
    ekf.step(w.t[1000], w.gyro[1000], w.accel[1000], w.knee[1000], w.ankle[1000], w.lidar[1000], True,
             bool(w.stance[1000]), imu_saturated=True)
    ekf.step(w.t[1001], [0.0, 40.0, 0.0], w.accel[1001], w.knee[1001], w.ankle[1001], w.lidar[1001], True,
             bool(w.stance[1001]))                                 # above the 2000 °/s full scale
    assert ekf.counters["imu_saturated"] == 2
    assert ekf.counters["accel_skipped"] >= 2                      # no tilt update from a clipped sample


def test_divergence_is_detected_and_reinitialised_at_the_next_stance(walk):
    ekf = LegEKF()
    w = walk
    det = StanceDetector()
    n1 = int(np.flatnonzero(~w.stance & (np.arange(w.t.size) > 1500))[0]) + 50     # mid swing
    for i in range(n1):
        ekf.step(w.t[i], w.gyro[i], w.accel[i], w.knee[i], w.ankle[i], w.lidar[i], True, det.update(w.fz[i]))
    # a wildly wrong sensor stretch: gyro and accel off by a lot for 0.2 s
    for i in range(n1, n1 + 200):
        ekf.step(w.t[i], w.gyro[i] + [0.0, 6.0, 0.0], w.accel[i] + [30.0, 0.0, 0.0], w.knee[i], w.ankle[i],
                 w.lidar[i], True, det.update(w.fz[i]))
    # back to good data: the LIDAR keeps disagreeing (gated) until the filter is declared diverged, and the
    # next stance re-initialises it; then the estimate is good again
    seen_diverged = False
    for i in range(n1 + 200, w.t.size):
        ekf.step(w.t[i], w.gyro[i], w.accel[i], w.knee[i], w.ankle[i], w.lidar[i], True, det.update(w.fz[i]))
        seen_diverged |= ekf.diverged
        if ekf.counters["reinits"]:
            break
    assert seen_diverged and ekf.counters["divergences"] == 1 and ekf.counters["lidar_gated"] > 300
    assert ekf.counters["reinits"] == 1 and not ekf.diverged
    start = i + 1
    est = run_ekf(ekf, w, start=start, stop=w.t.size)
    tail = slice(est["toe"].shape[0] - 300, None)
    toe_true = w.truth["toe"][start:][tail] - w.truth["anchor"][w.stance_index[start:][tail]] * [1, 1, 0]
    assert np.sqrt(np.mean(np.sum((est["toe"][tail] - toe_true) ** 2, axis=1))) < 0.02


# ---------------------------------------------------------------- accuracy

def _rmse_after_two_strides(w, use_lidar):
    n0 = int(np.flatnonzero(w.stance_index == 2)[0])             # skip two strides of convergence
    est = run_ekf(LegEKF(), w, use_lidar=use_lidar)
    return swing_rmse_mm(w, {k: v[n0:] for k, v in est.items()}, start=n0)


def test_synthetic_walk_accuracy_with_the_lidar():
    # the rig's default sensor noise (0.5 °/s gyro, 0.08 m/s² accel, 2 mm LIDAR, small biases)
    assert _rmse_after_two_strides(make_walk(5, seed=3), True) <= 10.0


def test_lidar_update_corrects_the_hip_height_after_a_height_error():
    """Mid-swing, the filter is told the hip is 3 cm higher than it is: with the LIDAR the height error
    is removed within 0.1 s; without it, it stays."""
    w = make_walk(3, seed=3)
    i0 = int(np.flatnonzero((w.stance_index == 2) & ~w.stance)[0]) + 40
    res = {}
    base = LegEKF()
    run_ekf(base, w, stop=i0)
    for use_lidar in (True, False):
        ekf = copy.deepcopy(base)
        ekf.x = ekf.x.copy()
        ekf.x[6] += 0.03            # higher: the ground constraints (eqs. 19-20) cannot help
        ekf.Sigma = ekf.Sigma.copy()
        ekf.Sigma[6, 6] += 0.03 ** 2
        est = run_ekf(ekf, w, use_lidar=use_lidar, start=i0, stop=i0 + 100)
        res[use_lidar] = abs(est["hip"][-1, 2] - w.truth["hip"][i0 + 99, 2])
    assert res[True] < 0.005 and res[False] > 0.02


def test_truth_initialised_noise_free_walk_is_nearly_exact():
    w = make_walk(2, seed=4, noise=False)
    ekf = LegEKF(params=EKFParams(init_sigma_tilt=math.radians(0.2), init_sigma_pos=0.002, init_sigma_vel=0.01))
    v0 = (w.truth["imu"][1] - w.truth["imu"][0]) / 1e-3
    ekf.reset(q=w.truth["q"][0], p=w.truth["imu"][0] - w.truth["anchor"][0], v=v0, knee=w.knee[0], ankle=w.ankle[0])
    est = run_ekf(ekf, w)
    assert swing_rmse_mm(w, est) < 3.0
    assert np.max(np.abs(est["thigh"] - w.truth["thigh"])) < math.radians(0.3)


def test_the_prediction_jacobian_blocks_land_where_their_names_say():
    """Each block of [F B] (_FB_BLOCKS) filled with its own number: F and B show them at their rows/columns."""
    from services.estimation.ekf import _FB_BLOCKS, _m_index, _m_scale
    idx = _m_index()
    assert idx.size == 70 and np.unique(idx).size == 70
    M = np.zeros((10, 16))
    vals = np.concatenate([np.full((b.rows.stop - b.rows.start) * (b.cols.stop - b.cols.start), k + 1.0)
                           for k, b in enumerate(_FB_BLOCKS)])
    M.reshape(-1)[idx] = vals
    assert np.all(M[0:4, 0:4] == 1) and np.all(M[4:7, 0:4] == 2) and np.all(M[7:10, 0:4] == 3)
    assert np.all(M[0:4, 10:13] == 4) and np.all(M[4:7, 13:16] == 5) and np.all(M[7:10, 13:16] == 6)
    assert np.count_nonzero(M) == 70
    dt = 1e-3
    s = _m_scale(dt)
    assert set(s[vals == 1]) == {1.0} and set(s[vals == 4]) == {dt / 2} and set(s[vals == 5]) == {dt * dt / 2}
