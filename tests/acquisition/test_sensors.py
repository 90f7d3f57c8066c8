"""Sensor models: noise statistics against their configuration, and readings against the truth kinematics."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from schemas.resolution import decimals_for, on_step, word_step
import pytest

from services.acquisition.calibrate_trips import MinJerkDriver
from services.acquisition.node import build_rig
from services.acquisition.sensors import G, INVALID_RANGE, SensorParams, SensorSuite
from services.common.config import Config
from services.common.leg_model import LegModel, LegParams


class _StillRig:
    """A rig frozen in one pose: the sensors' truth is known exactly."""

    def __init__(self, thigh=0.2, rng_m=0.8):
        self.thigh, self.thigh_vel, self.thigh_acc = thigh, 0.0, 0.0
        self.hip = [0.0, 0.0, 0.9]
        self.hip_acc = [0.0, 0.0, 0.0]
        self.knee, self.ankle, self.knee_vel, self.ankle_vel = 0.5, -0.1, 0.0, 0.0
        self.grf = np.array([10.0, 0.0, 700.0])
        self._r = rng_m

    def ray_cast(self, origin, direction, max_range):
        return self._r


def _sample(params, n=10000, rig=None, seed=0):
    rig = rig or _StillRig()
    s = SensorSuite(LegModel(), params, rng=np.random.default_rng(seed))
    return rig, s, [s.sample(rig) for _ in range(n)]


def test_white_noise_levels_match_configuration():
    p = SensorParams(gyro_noise_dps=0.8, gyro_bias_init_dps=0.0, gyro_bias_rw_dps_sqrt_s=0.0,
                     accel_noise_m_s2=0.15, accel_bias_init_m_s2=0.0, accel_bias_rw_m_s2_sqrt_s=0.0,
                     lidar_noise_m=0.003, lidar_dropout=0.0, load_noise_n=2.0)
    rig, s, rs = _sample(p)
    gyro = np.array([r.gyro for r in rs])
    accel = np.array([r.accel for r in rs])
    lid = np.array([r.range_m for r in rs])
    load = np.array([r.force_n for r in rs])
    assert gyro.std(axis=0) == pytest.approx([math.radians(0.8)] * 3, rel=0.03)
    assert accel.std(axis=0) == pytest.approx([0.15] * 3, rel=0.03)
    assert lid.std() == pytest.approx(0.003, rel=0.03)
    assert load.std(axis=0) == pytest.approx([2.0] * 3, rel=0.03)
    # Unbiased around the truth: still thigh at R_y(−0.2) reads gravity in its own frame.
    w, f = s.true_imu(rig.thigh, 0.0, 0.0, [0, 0, 0])
    assert w == pytest.approx([0, 0, 0])
    assert f == pytest.approx([G * math.sin(0.2), 0.0, G * math.cos(0.2)])
    assert accel.mean(axis=0) == pytest.approx(f, abs=4 * 0.15 / math.sqrt(len(rs)) + 1e-12)
    assert lid.mean() == pytest.approx(0.8, abs=1e-4)


def test_bias_random_walk_grows_like_sqrt_time():
    p = SensorParams(gyro_noise_dps=0.0, gyro_bias_init_dps=0.0, gyro_bias_rw_dps_sqrt_s=0.5,
                     accel_noise_m_s2=0.0, accel_bias_init_m_s2=0.0, accel_bias_rw_m_s2_sqrt_s=0.0)
    finals = []
    for seed in range(50):
        _, _, rs = _sample(p, n=250, seed=seed)      # 0.25 s
        finals.append(rs[-1].gyro[0])
    # After 0.25 s the walk has std 0.5 °/s·√s × √0.25 s.
    assert np.std(finals) == pytest.approx(math.radians(0.5) * 0.5, rel=0.3)


def test_dropouts_saturation_quantisation_and_nan_faults():
    p = SensorParams(lidar_dropout=0.1, gyro_range_dps=1.0, gyro_noise_dps=2.0, nan_rate=0.05,
                     knee_encoder_bits=10)
    _, _, rs = _sample(p, n=10000)
    valid = np.array([r.lidar_valid for r in rs])
    assert 1 - valid.mean() == pytest.approx(0.1, abs=0.015)
    assert all(r.range_m == INVALID_RANGE for r in rs if not r.lidar_valid)
    # The NaN fault is the nasty kind: a NaN that still claims to be valid.
    assert np.mean([math.isnan(r.range_m) for r in rs if r.lidar_valid]) == pytest.approx(0.05, abs=0.012)
    assert np.mean([r.saturated for r in rs]) > 0.3
    g = np.array([r.gyro for r in rs if not math.isnan(r.gyro[0])])
    # clipped at the word's end, ±range, then written in decimal: at most half a last digit beyond it
    lsb = word_step(math.radians(1.0), 16)
    assert np.abs(g).max() <= math.radians(1.0) + 0.5 * 10.0 ** -decimals_for(lsb)
    assert np.allclose(g / lsb, np.round(g / lsb), atol=0.25)        # whole LSBs
    knee = np.array([r.knee_deg for r in rs if not math.isnan(r.knee_deg)])
    q = 360.0 / 1024
    # whole counts, written with the decimals that keep a count within a quarter of a step
    assert np.allclose(knee / q, np.round(knee / q), atol=0.25)
    assert np.mean([math.isnan(r.knee_deg) for r in rs]) == pytest.approx(0.05, abs=0.01)


def test_out_of_range_lidar_is_invalid():
    p = SensorParams(lidar_dropout=0.0, lidar_max_m=0.5)
    _, _, rs = _sample(p, n=200, rig=_StillRig(rng_m=math.inf))
    assert not any(r.lidar_valid for r in rs)


@pytest.fixture(scope="module")
def walking():
    """3 s of rig + min-jerk with sensors, truth logged each millisecond."""
    cfg = Config()
    cfg.update({"rig.seed": 11})
    rig = build_rig(cfg)
    sens = SensorSuite(rig.model, SensorParams(), rng=np.random.default_rng(3))
    drive = MinJerkDriver(rig)
    log = []
    for _ in range(3000):
        rig.step(drive)
        r = sens.sample(rig)
        log.append((rig.thigh, rig.hip.copy(), rig.phase, r))
        rig.drain()
    rig.close()
    return rig.model, log


def test_imu_agrees_with_truth_kinematics_within_noise(walking):
    model, log = walking
    p = SensorParams()
    th = np.array([x[0] for x in log])
    hip = np.array([x[1] for x in log])
    gyro = np.array([x[3].gyro for x in log])
    accel = np.array([x[3].accel for x in log])
    dt = 1e-3
    # Independent of the sensor code: differentiate the logged truth numerically.
    R = np.array([[[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]] for a in th])
    p_imu = hip + np.einsum("nij,j->ni", R, model.r_I)
    a_world = np.gradient(np.gradient(p_imu, dt, axis=0), dt, axis=0)
    f_world = a_world + np.array([0, 0, G])
    f_imu = np.einsum("nji,nj->ni", R, f_world)        # R_TI = I by default
    w_y = -np.gradient(th, dt)
    sl = slice(5, -5)
    gyro_res = gyro[sl, 1] - w_y[sl]
    accel_res = accel[sl] - f_imu[sl]
    # Noise plus bias: residuals sit within a few sigma nearly everywhere (gait-event
    # kinks make a few finite-difference samples worse).
    g_sig = math.radians(p.gyro_noise_dps) + math.radians(3 * p.gyro_bias_init_dps)
    a_sig = p.accel_noise_m_s2 + 3 * p.accel_bias_init_m_s2
    assert np.percentile(np.abs(gyro_res), 99) < 4 * g_sig
    assert np.percentile(np.abs(accel_res), 95) < 4 * a_sig
    assert np.median(np.abs(accel_res)) < a_sig
    # And the signal is really there (gyro swings by tens of deg/s in walking).
    assert np.ptp(gyro[:, 1]) > math.radians(100)


def test_lidar_agrees_with_beam_geometry(walking):
    model, log = walking
    th = np.array([x[0] for x in log])
    hip = np.array([x[1] for x in log])
    R = np.array([[[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]] for a in th])
    lid0 = hip + np.einsum("nij,j->ni", R, model.r_L)
    beam = np.einsum("nij,j->ni", R, model.beam_thigh)
    ell = model.lidar_length_world(lid0, beam)
    meas = np.array([x[3].range_m for x in log])
    valid = np.array([x[3].lidar_valid for x in log])
    assert valid.mean() > 0.9
    res = meas[valid] - ell[valid]
    # The ray may hit the prosthesis' own foot (shorter than the ground), never longer.
    on_ground = np.abs(res) < 5 * SensorParams().lidar_noise_m
    assert on_ground.mean() > 0.9
    assert np.std(res[on_ground]) == pytest.approx(SensorParams().lidar_noise_m, rel=0.15)
    assert np.all(res > -5 * SensorParams().lidar_noise_m)


class _MovingRig(_StillRig):
    """A pose with rates and accelerations; records the ray the LIDAR casts."""

    def __init__(self):
        super().__init__(thigh=0.35)
        self.thigh_vel, self.thigh_acc = -2.1, 17.0
        self.hip, self.hip_acc = [0.31, 0.02, 0.87], [1.3, -0.2, -4.1]
        self.rays = []

    def ray_cast(self, origin, direction, max_range):
        self.rays.append((origin, direction))
        return self._r


def test_sample_is_exactly_the_reference_geometry_without_noise():
    """sample() inlines true_imu() and lidar_ray() for speed: noise-free, it must equal them bit for bit."""
    p = SensorParams(gyro_noise_dps=0.0, gyro_bias_init_dps=0.0, gyro_bias_rw_dps_sqrt_s=0.0, accel_noise_m_s2=0.0,
                     accel_bias_init_m_s2=0.0, accel_bias_rw_m_s2_sqrt_s=0.0, lidar_noise_m=0.0, lidar_dropout=0.0,
                     load_noise_n=0.0)
    rig = _MovingRig()
    s = SensorSuite(LegModel(), p, rng=np.random.default_rng(3))
    r = s.sample(rig)
    w, f = s.true_imu(rig.thigh, rig.thigh_vel, rig.thigh_acc, rig.hip_acc)
    # ... then read out as the parts' words: whole LSBs, written in decimal (schemas/resolution.py)
    assert r.gyro == [on_step(x, s.gyro_lsb, s.d_gyro) for x in w] and r.accel == [on_step(x, s.accel_lsb, s.d_accel) for x in f]
    # half an LSB of quantisation, and at most a quarter of one more from writing it in decimal
    assert max(abs(a - b) for a, b in zip(r.gyro, w)) <= 0.75 * s.gyro_lsb
    assert max(abs(a - b) for a, b in zip(r.accel, f)) <= 0.75 * s.accel_lsb
    assert rig.rays == [s.lidar_ray(rig.hip, rig.thigh)]
    assert r.force_n == [on_step(x, s.load_lsb, s.d_load) for x in (10.0, 0.0, 700.0)]
    assert r.range_m == 0.8 and r.lidar_valid
