"""Sensor models of the rig, all seeded, all at 1 kHz, computed from the true kinematics.

Defaults are plausible for the paper's hardware (values per 1 kHz sample):

* **IMU** (YEI Technologies 3-Space, on the thigh socket): gyro range ±2000 °/s,
  white noise 0.5 °/s rms (≈ 0.016 °/s/√Hz over its 500 Hz band... the
  3-Space's MEMS gyro is specified near 0.03 °/s/√Hz, so 0.5 °/s is a
  conservative upper figure), bias random walk 0.01 °/s/√s from an initial
  bias of 0.2 °/s rms; accelerometer range ±8 g, white noise 0.08 m/s² rms
  (≈ 400 µg/√Hz), bias random walk 0.001 m/s²/√s from 0.02 m/s² rms.  The
  accelerometer reads specific force R_OIᵀ (a − g) at the IMU point; the
  gyro the thigh's angular rate in the IMU frame.  Saturation clips and flags.
* **1-D LIDAR** (SICK OD1000-6001): a pybullet ray cast from Lid0 along the
  beam (so it sees the ground, or the prosthesis' own foot if it swings into
  the beam), range 0.05–6 m, 2 mm rms noise, 0.2% random dropouts; invalid
  readings have ``valid = False`` and ``range_m = 0`` (JSON cannot carry NaN).
* **Encoders**: knee and ankle AS5048B magnetic absolute encoders, 14 bits a
  turn (0.022°); velocity is the drive's first difference of the quantised
  angle, low-passed at 150 Hz (first order).
* **Load cell** (six-axis pylon load cell): 1.5 N rms per axis, ±3000 N range.

**Resolution** (issue 25; ``schemas/resolution.py`` holds the table): every reading leaves the
part at the part's own resolution, as hardware reports it — the IMU in whole LSBs of its
16-bit word over ±range (``sensors.imu.word_bits``: 0.061 °/s, 2.4 mm/s²), the encoders in
whole counts, the LIDAR in whole 1 mm steps (``sensors.lidar.step_m``), the load cell in whole
LSBs of its 16-bit ADC over ±range (``sensors.load.adc_bits``: 0.092 N).  A count is then
written in decimal with the fewest decimals that keep it within a quarter of a step
(:func:`schemas.resolution.decimals_for`): short JSON, counts recoverable.  Saturation clips at
±range (the word's end) and flags.

Fault knobs (``sensors.fault.*`` and the ranges) exist so tests can provoke the
failure paths: NaN injection on any stream, LIDAR dropout rate, IMU ranges
small enough to saturate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from schemas.resolution import ENCODER_VELOCITY_DPS, decimals_for, decimals_of, word_step
from services.common.knobs import Configurable, knob
from services.common.leg_model import LegModel

G = 9.81
BLOCK = 1024
INVALID_RANGE = 0.0   # range_m of a reading with valid = False
_R2D = 180.0 / math.pi
_INF = math.inf


@dataclass(frozen=True)
class SensorParams(Configurable):
    """Sensor models (keys ``sensors.*``, configuration units)."""

    gyro_noise_dps: float = knob("sensors.imu.gyro_noise_dps")
    gyro_bias_init_dps: float = knob("sensors.imu.gyro_bias_init_dps")
    gyro_bias_rw_dps_sqrt_s: float = knob("sensors.imu.gyro_bias_rw_dps_sqrt_s")
    gyro_range_dps: float = knob("sensors.imu.gyro_range_dps")
    accel_noise_m_s2: float = knob("sensors.imu.accel_noise_m_s2")
    accel_bias_init_m_s2: float = knob("sensors.imu.accel_bias_init_m_s2")
    accel_bias_rw_m_s2_sqrt_s: float = knob("sensors.imu.accel_bias_rw_m_s2_sqrt_s")
    accel_range_g: float = knob("sensors.imu.accel_range_g")
    imu_word_bits: int = knob("sensors.imu.word_bits")
    lidar_noise_m: float = knob("sensors.lidar.noise_m")
    lidar_min_m: float = knob("sensors.lidar.min_m")
    lidar_max_m: float = knob("sensors.lidar.max_m")
    lidar_dropout: float = knob("sensors.lidar.dropout")
    lidar_step_m: float = knob("sensors.lidar.step_m")
    knee_encoder_bits: int = knob("sensors.encoder.knee_bits")
    ankle_encoder_bits: int = knob("sensors.encoder.ankle_bits")
    velocity_cutoff_hz: float = knob("sensors.encoder.velocity_cutoff_hz")
    load_noise_n: float = knob("sensors.load.noise_n")
    load_range_n: float = knob("sensors.load.range_n")
    load_adc_bits: int = knob("sensors.load.adc_bits")
    nan_rate: float = knob("sensors.fault.nan_rate")   # fault: probability per sample and stream of a NaN reading


class _Noise:
    """Standard normals and uniforms drawn in blocks: same numbers as one-at-a-time, less overhead."""

    def __init__(self, rng: np.random.Generator, width: int):
        self.rng, self.width = rng, width
        self._i = BLOCK

    def next(self) -> tuple[np.ndarray, np.ndarray]:
        if self._i >= BLOCK:
            self._n = self.rng.standard_normal((BLOCK, self.width))
            self._u = self.rng.random((BLOCK, self.width))
            self._nl, self._ul = self._n.tolist(), self._u.tolist()
            self._i = 0
        i = self._i
        self._i += 1
        return self._nl[i], self._ul[i]


@dataclass
class Reading:
    gyro: list
    accel: list
    saturated: bool
    range_m: float
    lidar_valid: bool
    knee_deg: float
    knee_vel_dps: float
    ankle_deg: float
    ankle_vel_dps: float
    force_n: list
    true_range_m: float


class SensorSuite:
    """IMU, LIDAR, encoders and load cell of one rig. Deterministic for its Generator."""

    def __init__(self, model: LegModel, params: SensorParams | None = None, rng: np.random.Generator | None = None,
                 dt: float = 1e-3):
        self.p = p = params or SensorParams()
        self.model = model
        self.dt = dt
        rng = rng if rng is not None else np.random.default_rng(0)
        self.noise = _Noise(rng, 19)
        d2r = math.pi / 180.0
        self.gyro_bias = (rng.standard_normal(3) * p.gyro_bias_init_dps * d2r).tolist()
        self.accel_bias = (rng.standard_normal(3) * p.accel_bias_init_m_s2).tolist()
        self._rI = model.r_I.tolist()
        self._rL = model.r_L.tolist()
        self._beam = model.beam_thigh.tolist()
        self._RTIt = model.R_TI.T.reshape(-1).tolist()
        self._gyro_rw = p.gyro_bias_rw_dps_sqrt_s * d2r * math.sqrt(dt)
        self._accel_rw = p.accel_bias_rw_m_s2_sqrt_s * math.sqrt(dt)
        self._gyro_n = p.gyro_noise_dps * d2r
        self._g_lim, self._a_lim = p.gyro_range_dps * d2r, p.accel_range_g * G
        self.R_TI_T = model.R_TI.T.copy()
        self.r_I = model.r_I.copy()
        self.r_L = model.r_L.copy()
        self.beam_thigh = model.beam_thigh.copy()
        self.q_knee = 2 * math.pi / (1 << p.knee_encoder_bits)
        self.q_ankle = 2 * math.pi / (1 << p.ankle_encoder_bits)
        # the parts' steps (schemas/resolution.py) and the decimals each is written with
        self.gyro_lsb = word_step(self._g_lim, p.imu_word_bits)                   # rad/s
        self.accel_lsb = word_step(self._a_lim, p.imu_word_bits)                  # m/s²
        self.load_lsb = word_step(p.load_range_n, p.load_adc_bits)                # N
        self.lidar_step = p.lidar_step_m
        self.d_gyro, self.d_accel = decimals_for(self.gyro_lsb), decimals_for(self.accel_lsb)
        self.d_load, self.d_lidar = decimals_for(self.load_lsb), decimals_of(self.lidar_step)
        self.q_knee_deg, self.q_ankle_deg = self.q_knee * _R2D, self.q_ankle * _R2D
        self.d_knee, self.d_ankle = decimals_for(self.q_knee_deg), decimals_for(self.q_ankle_deg)
        self.d_vel = decimals_of(ENCODER_VELOCITY_DPS)
        # 10^decimals as whole numbers: k / 10^d is the double nearest the decimal (short JSON)
        self.p_gyro, self.p_accel, self.p_load, self.p_lidar = (10 ** d for d in (self.d_gyro, self.d_accel,
                                                                                   self.d_load, self.d_lidar))
        self.p_knee, self.p_ankle, self.p_vel = 10 ** self.d_knee, 10 ** self.d_ankle, 10 ** self.d_vel
        self._prev = None
        self._vel = [0.0, 0.0]
        self._alpha = 1.0 - math.exp(-2 * math.pi * p.velocity_cutoff_hz * dt)

    # -- the true quantities
    def true_imu(self, thigh: float, thigh_vel: float, thigh_acc: float, hip_acc) -> tuple[list, list]:
        """True angular rate and specific force in the IMU frame (rigid thigh rotating about y).

        The thigh is R_y(−θh), so its rate is ω = (0, −θ̇h, 0) and its angular acceleration
        α = (0, −θ̈h, 0); the IMU point at r = R r_I (:meth:`LegModel.sagittal_fast`) accelerates by
        a_hip + α × r + ω × (ω × r).  Python floats: this runs every millisecond.
        """
        c, s = math.cos(thigh), math.sin(thigh)
        rx, _, rz = LegModel.sagittal_fast(c, s, self._rI)
        wy, ay = -thigh_vel, -thigh_acc
        ax = hip_acc[0] + ay * rz - wy * wy * rx
        az = hip_acc[2] - ay * rx - wy * wy * rz
        fz = az + G
        # world → thigh: R_y(−θ)ᵀ = R_y(θ); then thigh → IMU: R_TIᵀ.
        tx, ty, tz = c * ax + s * fz, hip_acc[1], -s * ax + c * fz
        M = self._RTIt
        f = [M[0] * tx + M[1] * ty + M[2] * tz, M[3] * tx + M[4] * ty + M[5] * tz, M[6] * tx + M[7] * ty + M[8] * tz]
        w = [M[1] * wy, M[4] * wy, M[7] * wy]
        return w, f

    def lidar_ray(self, hip, thigh: float) -> tuple[list, list]:
        """Lid0 and unit beam in the world, for the thigh at R_y(−θh)."""
        c, s = math.cos(thigh), math.sin(thigh)
        return list(LegModel.sagittal_fast(c, s, self._rL, hip)), list(LegModel.sagittal_fast(c, s, self._beam))

    def sample(self, rig) -> Reading:
        p, dt = self.p, self.dt
        # this sample's draws: gyro and accel white noise, their bias random-walk steps, LIDAR and load noise;
        # uniforms: LIDAR dropout and the NaN faults of the four streams
        n, u = self.noise.next()
        (ng0, ng1, ng2, na0, na1, na2, wg0, wg1, wg2, wa0, wa1, wa2, n_lidar, nf0, nf1, nf2) = n[:16]
        gb, ab = self.gyro_bias, self.accel_bias
        sg, sa = self._gyro_rw, self._accel_rw
        gb[0] += wg0 * sg
        gb[1] += wg1 * sg
        gb[2] += wg2 * sg
        ab[0] += wa0 * sa
        ab[1] += wa1 * sa
        ab[2] += wa2 * sa
        w, f = self.true_imu(rig.thigh, rig.thigh_vel, rig.thigh_acc, rig.hip_acc)
        gn, an = self._gyro_n, p.accel_noise_m_s2
        gyro = [w[0] + gb[0] + ng0 * gn, w[1] + gb[1] + ng1 * gn, w[2] + gb[2] + ng2 * gn]
        accel = [f[0] + ab[0] + na0 * an, f[1] + ab[1] + na1 * an, f[2] + ab[2] + na2 * an]
        g_lim, a_lim = self._g_lim, self._a_lim
        sat = (max(abs(gyro[0]), abs(gyro[1]), abs(gyro[2])) >= g_lim
               or max(abs(accel[0]), abs(accel[1]), abs(accel[2])) >= a_lim)
        if sat:
            gyro = [min(max(v, -g_lim), g_lim) for v in gyro]
            accel = [min(max(v, -a_lim), a_lim) for v in accel]
        # the output word: whole LSBs (±range is the word's end), written in decimal
        # (round(k · lsb · 10^d) / 10^d: schemas.resolution.on_step, inlined for this 1 kHz path)
        lg, la, pg, pa = self.gyro_lsb, self.accel_lsb, self.p_gyro, self.p_accel
        gyro = [round(round(gyro[0] / lg) * lg * pg) / pg, round(round(gyro[1] / lg) * lg * pg) / pg,
                round(round(gyro[2] / lg) * lg * pg) / pg]
        accel = [round(round(accel[0] / la) * la * pa) / pa, round(round(accel[1] / la) * la * pa) / pa,
                 round(round(accel[2] / la) * la * pa) / pa]
        lid0, beam = self.lidar_ray(rig.hip, rig.thigh)
        true_range = rig.ray_cast(lid0, beam, p.lidar_max_m)
        ls = self.lidar_step
        rng_m = true_range + n_lidar * p.lidar_noise_m
        if rng_m < _INF:       # a ray that hit nothing is out of range (invalid below), not a count
            rng_m = round(round(rng_m / ls) * ls * self.p_lidar) / self.p_lidar   # whole steps
        valid = bool(p.lidar_min_m <= rng_m <= p.lidar_max_m and u[0] >= p.lidar_dropout)
        if not valid:
            # Not NaN: JSON has no NaN (msgspec writes null, which no longer decodes as a float),
            # and a dropout is normal operation that a recording must keep.
            rng_m = INVALID_RANGE

        qk, qa = self.q_knee, self.q_ankle
        ck, ca = round(rig.knee / qk), round(rig.ankle / qa)      # whole counts
        knee, ankle = ck * qk, ca * qa
        vel = self._vel
        if self._prev is None:
            self._prev = (knee, ankle)
            vel = self._vel = [rig.knee_vel, rig.ankle_vel]
        a = self._alpha
        prev = self._prev
        vel[0] += a * ((knee - prev[0]) / dt - vel[0])
        vel[1] += a * ((ankle - prev[1]) / dt - vel[1])
        self._prev = (knee, ankle)

        L, ln, grf = p.load_range_n, p.load_noise_n, rig.grf
        f0, f1, f2 = float(grf[0]) + nf0 * ln, float(grf[1]) + nf1 * ln, float(grf[2]) + nf2 * ln
        lf, pf = self.load_lsb, self.p_load
        force_l = [round(round(min(max(f0, -L), L) / lf) * lf * pf) / pf,
                   round(round(min(max(f1, -L), L) / lf) * lf * pf) / pf,
                   round(round(min(max(f2, -L), L) / lf) * lf * pf) / pf]
        gyro_l, accel_l = gyro, accel
        r2d = _R2D
        # whole counts in degrees, written in decimal; the drive reports its velocity to 0.01 °/s
        pk, pa, pv = self.p_knee, self.p_ankle, self.p_vel
        knee_deg = round(ck * self.q_knee_deg * pk) / pk
        ankle_deg = round(ca * self.q_ankle_deg * pa) / pa
        kv, av = round(vel[0] * r2d * pv) / pv, round(vel[1] * r2d * pv) / pv
        if p.nan_rate > 0.0:
            # Fault injection: each stream independently loses a sample to NaN.
            if u[1] < p.nan_rate:
                gyro_l = [math.nan] * 3
                accel_l = [math.nan] * 3
            if u[2] < p.nan_rate and valid:
                rng_m = math.nan     # the nasty kind: NaN flagged valid
            if u[3] < p.nan_rate:
                knee_deg = kv = math.nan
            if u[4] < p.nan_rate:
                force_l = [math.nan] * 3
        return Reading(gyro_l, accel_l, sat, rng_m, valid, knee_deg, kv, ankle_deg, av, force_l, true_range)
