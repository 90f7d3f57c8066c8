"""The leg's unit conversion, in one place: SDK device readings ↔ the topic map's SensorFrame.

The SDK reports joint encoders (AS5048B ``position``) and actuator output positions in radians,
IMU specific force in m/s² and angular rate in rad/s in the device's own axes, the load cell in
N and N·m, and Dephy motor current in mA.  The topic map wants degrees and deg/s for the joints
(knee flexion and ankle dorsiflexion positive), the IMU in its own frame (rad/s, m/s²), the
ground's force on the foot in N and the beam length in m (``schemas/messages.py``).

The leg's calibration (``osl.*`` keys of its TOML, fitted by ``swingsafe calibrate --source osl``)
enters here only: joint = sign · (encoder − zero), force = signs ⊙ load cell.  The inverse
(:func:`readings_from_frame`) turns a recorded frame back into what the devices would have read;
the offline lab feeds it to the SDK's offline devices.  ``RESOLUTION`` is each part's
resolution, for quantising a feed to the parts (issue 25's table can take its place).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

from schemas.messages import SensorFrame
from services.acquisition.osl.lidar import RangeReading

R2D = 180.0 / math.pi

# part resolutions, SDK units
RESOLUTION = {
    "as5048b_rad": 2 * math.pi / 2 ** 14,      # 14-bit magnetic joint encoder
    "dephy_motor_rad": 2 * math.pi / 16384,    # Dephy actuator motor encoder (DEPHY_ACTUATOR_CONSTANTS)
    "lidarlite_v3hp_m": 0.01,                  # FULL_DELAY is in cm
}


@dataclass(frozen=True)
class JointCal:
    """joint (deg) = sign · (encoder (deg) − zero_deg)."""
    sign: float = 1.0
    zero_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.sign not in (1.0, -1.0):
            raise ValueError(f"encoder sign must be +1 or -1, got {self.sign}")

    def joint_deg(self, encoder_rad: float) -> float:
        return self.sign * (encoder_rad * R2D - self.zero_deg)

    def encoder_rad(self, joint_deg: float) -> float:
        return (self.sign * joint_deg + self.zero_deg) / R2D


@dataclass(frozen=True)
class LegUnits:
    knee: JointCal = JointCal()
    ankle: JointCal = JointCal()
    load_signs: tuple[float, float, float] = (1.0, 1.0, 1.0)    # load cell axes → the ground's force on the foot

    @classmethod
    def from_config(cls, cfg: Mapping) -> "LegUnits":
        return cls(JointCal(float(cfg["osl.knee_encoder_sign"]), float(cfg["osl.knee_encoder_zero_deg"])),
                   JointCal(float(cfg["osl.ankle_encoder_sign"]), float(cfg["osl.ankle_encoder_zero_deg"])),
                   tuple(float(s) for s in cfg["osl.loadcell_signs"]))


@dataclass
class Readings:
    """One tick of the SDK devices, in SDK units."""
    knee_enc_rad: float = 0.0          # AS5048B.position
    ankle_enc_rad: float = 0.0
    knee_motor_rad: float = 0.0        # DephyActuator.output_position (motor / gear ratio)
    ankle_motor_rad: float = 0.0
    knee_current_ma: float = 0.0       # DephyActuator.motor_current
    ankle_current_ma: float = 0.0
    acc: tuple[float, float, float] = (0.0, 0.0, 9.81)     # IMU specific force, m/s², device axes
    gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)     # IMU angular rate, rad/s
    force: tuple[float, float, float] = (0.0, 0.0, 0.0)    # load cell fx, fy, fz, N
    moment: tuple[float, float, float] = (0.0, 0.0, 0.0)   # load cell mx, my, mz, N·m
    range_raw_m: float | None = None                       # the range sensor's raw distance (None: none)
    extra: dict = field(default_factory=dict)


class JointRate:
    """Encoder velocity: the difference of consecutive angles through a first-order low-pass.

    (The SDK's AS5048B ``velocity`` logs a warning on every read and is not linearised; the
    simulated encoders differentiate and low-pass the same way, ``sensors.encoder.velocity_cutoff_hz``.)"""

    def __init__(self, cutoff_hz: float, dt: float):
        self.a = 1.0 - math.exp(-2 * math.pi * cutoff_hz * dt)
        self.dt = dt
        self.prev: float | None = None
        self.v = 0.0

    def __call__(self, x: float) -> float:
        if self.prev is not None and math.isfinite(x) and math.isfinite(self.prev):
            self.v += self.a * ((x - self.prev) / self.dt - self.v)
        if math.isfinite(x):
            self.prev = x
        return self.v


def frame_from_readings(t: float, r: Readings, u: LegUnits, rng: RangeReading, knee_vel_dps: float,
                        ankle_vel_dps: float, saturated: bool = False) -> SensorFrame:
    """The SensorFrame of one tick (message units). Callers check finiteness first (a NaN never
    goes on the bus: JSON has none)."""
    s = u.load_signs
    return SensorFrame(t=t, gyro=[float(x) for x in r.gyro], accel=[float(x) for x in r.acc],
                       range_m=float(rng.range_m), lidar_valid=bool(rng.valid),
                       knee_deg=u.knee.joint_deg(r.knee_enc_rad), knee_vel_dps=float(knee_vel_dps),
                       ankle_deg=u.ankle.joint_deg(r.ankle_enc_rad), ankle_vel_dps=float(ankle_vel_dps),
                       force_n=[s[0] * r.force[0], s[1] * r.force[1], s[2] * r.force[2]], saturated=saturated)


def readings_from_frame(f: SensorFrame, u: LegUnits) -> Readings:
    """What the devices read when the frame was taken (the inverse of :func:`frame_from_readings`).
    The actuators' output positions are taken equal to the joint encoders' (a stiff transmission)."""
    k, a = u.knee.encoder_rad(f.knee_deg), u.ankle.encoder_rad(f.ankle_deg)
    s = u.load_signs
    return Readings(knee_enc_rad=k, ankle_enc_rad=a, knee_motor_rad=u.knee.sign * f.knee_deg / R2D,
                    ankle_motor_rad=u.ankle.sign * f.ankle_deg / R2D, acc=tuple(f.accel), gyro=tuple(f.gyro),
                    force=(f.force_n[0] * s[0], f.force_n[1] * s[1], f.force_n[2] * s[2]),
                    range_raw_m=f.range_m if f.lidar_valid else None)


def joint_from_motor_deg(motor_rad: float, cal: JointCal) -> float:
    """The joint angle the actuator's own encoder implies (after homing aligned its zero), deg."""
    return cal.sign * motor_rad * R2D
