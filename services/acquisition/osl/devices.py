"""The leg's SDK devices, built from its configuration: two Dephy actuators, two AS5048B joint
encoders, the thigh IMU, the load-cell amplifier, and the range sensor (:mod:`.lidar`).

Only this module and :mod:`.source` import ``opensourceleg`` (the leg's environment).  With
``osl.offline = true`` every SDK device is built with ``offline=True`` (the SDK's
:class:`opensourceleg.common.offline.OfflineMixin`: hardware methods become no-ops, hardware
properties constants).  A *fed* offline device (``Fed*`` below) is the same SDK class whose
readings come from :meth:`feed` instead of the offline constants: it narrows the mixin's
documented ``_OFFLINE_PROPERTIES`` hook to what has no reading (so the mixin does not replace the
fed properties), and keeps every command the SDK received — the mixin routes each hardware method
to ``_offline_method_stub(name, *args)``, which the fed actuator records instead of only logging.
"""
from __future__ import annotations

import math
import os
import tempfile
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from opensourceleg.logging import LOGGER, Logger, LogLevel

# The SDK's logger (a singleton) opens a log file in the working directory at its first message,
# and some modules log when imported (the Lord IMU's "no mscl"): its documented constructor
# re-configures it, before those imports, to warnings only, in a folder of its own.
SDK_LOG_DIR = os.path.join(tempfile.gettempdir(), f"swingsafe-osl-sdk-{os.getuid()}")
os.makedirs(SDK_LOG_DIR, exist_ok=True)
Logger(log_path=SDK_LOG_DIR, file_level=LogLevel.WARNING, stream_level=LogLevel.WARNING, enable_csv_logging=False)
LOGGER.setLevel(LogLevel.WARNING.value)      # (a logging.Logger: records below it are not even made)

from opensourceleg.actuators.base import CONTROL_MODES  # noqa: E402
from opensourceleg.actuators.dephy import DephyActuator  # noqa: E402
from opensourceleg.sensors.encoder import AS5048B  # noqa: E402
from opensourceleg.sensors.imu import LordMicrostrainIMU  # noqa: E402
from opensourceleg.sensors.loadcell import DephyLoadcellAmplifier  # noqa: E402

from services.acquisition.osl.lidar import FedRange, LidarLiteV3HP, RangeSensor
from services.acquisition.osl.units import Readings
from services.common.errors import UserError


@dataclass
class SentCommand:
    """One call the SDK actuator received (offline: recorded by the fed actuator)."""
    method: str
    args: tuple
    kwargs: dict
    mode: str


class FedDephyActuator(DephyActuator):
    _OFFLINE_PROPERTIES: ClassVar[list[str]] = ["motor_voltage", "motor_torque", "case_temperature",
                                                "winding_temperature"]

    def __init__(self, *a, **kw):
        self._fed_motor_rad = 0.0
        self._fed_motor_vel = 0.0
        self._fed_current_ma = 0.0
        self.sent: deque[SentCommand] = deque(maxlen=200_000)
        super().__init__(*a, **kw)

    def feed(self, output_rad: float, current_ma: float = 0.0) -> None:
        """The actuator's next reading: output position (rad, after the gear) and motor current (mA)."""
        self._fed_motor_rad = output_rad * self.gear_ratio
        self._fed_current_ma = current_ma

    def _offline_method_stub(self, method_name: str, *args: Any, **kwargs: Any) -> None:
        if method_name == "update":
            return
        self.sent.append(SentCommand(method_name, args, kwargs, self.mode.name))

    @property
    def motor_position(self) -> float:
        return self._fed_motor_rad - self.motor_zero_position

    @property
    def motor_velocity(self) -> float:
        return self._fed_motor_vel

    @property
    def motor_current(self) -> float:
        return self._fed_current_ma


class FedAS5048B(AS5048B):
    _OFFLINE_PROPERTIES: ClassVar[list[str]] = ["data", "is_streaming"]

    def __init__(self, *a, **kw):
        self._fed_rad = 0.0
        super().__init__(*a, **kw)

    def feed(self, position_rad: float) -> None:
        self._fed_rad = position_rad

    @property
    def position(self) -> float:
        return self._fed_rad


class FedLordMicrostrainIMU(LordMicrostrainIMU):
    # (on x86 the only SDK IMU that can be built offline: BNO055's constructor needs the
    # aarch64-only adafruit packages even with offline=True)
    _OFFLINE_PROPERTIES: ClassVar[list[str]] = ["is_streaming", "roll", "pitch", "yaw", "vel_x", "vel_y",
                                                "vel_z", "timestamp"]

    def __init__(self, *a, **kw):
        self._fed = {"estLinearAccelX": 0.0, "estLinearAccelY": 0.0, "estLinearAccelZ": 9.81,
                     "estAngularRateX": 0.0, "estAngularRateY": 0.0, "estAngularRateZ": 0.0}
        super().__init__(*a, **kw)

    def feed(self, acc, gyro) -> None:
        f = self._fed
        f["estLinearAccelX"], f["estLinearAccelY"], f["estLinearAccelZ"] = acc
        f["estAngularRateX"], f["estAngularRateY"], f["estAngularRateZ"] = gyro

    @property
    def data(self) -> dict:
        return self._fed

    acc_x = property(lambda self: self._fed["estLinearAccelX"])
    acc_y = property(lambda self: self._fed["estLinearAccelY"])
    acc_z = property(lambda self: self._fed["estLinearAccelZ"])


class FedDephyLoadcell(DephyLoadcellAmplifier):
    _OFFLINE_PROPERTIES: ClassVar[list[str]] = ["data", "is_streaming", "is_calibrated"]

    def __init__(self, *a, **kw):
        self._fed = [0.0] * 6
        super().__init__(*a, **kw)

    def feed(self, force, moment=(0.0, 0.0, 0.0)) -> None:
        self._fed = [*force, *moment]

    fx = property(lambda self: self._fed[0])
    fy = property(lambda self: self._fed[1])
    fz = property(lambda self: self._fed[2])
    mx = property(lambda self: self._fed[3])
    my = property(lambda self: self._fed[4])
    mz = property(lambda self: self._fed[5])


class LegDevices:
    """The SDK devices of one leg and how one tick reads them (SDK units, :class:`Readings`)."""

    def __init__(self, cfg):
        off = bool(cfg["osl.offline"])
        self.offline = off
        ratio = {"knee": float(cfg["osl.knee_gear_ratio"]), "ankle": float(cfg["osl.ankle_gear_ratio"])}
        fw = str(cfg["osl.dephy_firmware"])
        Act, Enc, Imu, Lc = ((FedDephyActuator, FedAS5048B, FedLordMicrostrainIMU, FedDephyLoadcell) if off else
                             (DephyActuator, AS5048B, None, DephyLoadcellAmplifier))
        self.actuators = {j: Act(tag=j, firmware_version=fw, port=str(cfg[f"osl.{j}_port"]), gear_ratio=ratio[j],
                                 frequency=1000, offline=off) for j in ("knee", "ankle")}
        self.encoders = {j: Enc(tag=f"{j}_encoder", bus=str(cfg["osl.encoder_bus"]),
                                A1_adr_pin=bool(cfg[f"osl.{j}_encoder_a1"]), A2_adr_pin=bool(cfg[f"osl.{j}_encoder_a2"]),
                                offline=off) for j in ("knee", "ankle")}
        self.imu_kind = str(cfg["osl.imu"])
        if off:
            self.imu = Imu(tag="thigh_imu", offline=True)
        elif self.imu_kind == "bno055":
            from opensourceleg.sensors.imu import BNO055

            self.imu = BNO055(tag="thigh_imu", addr=int(cfg["osl.imu_address"]))
        else:
            self.imu = LordMicrostrainIMU(tag="thigh_imu", port=str(cfg["osl.imu_port"]), frequency=1000)
        m = np.asarray(cfg["osl.loadcell_matrix"], dtype=np.double)
        if m.size != 36:
            raise UserError(f"osl.loadcell_matrix: needs 36 numbers (6×6, row-major), got {m.size}")
        self.loadcell = Lc(calibration_matrix=m.reshape(6, 6), tag="loadcell", bus=int(cfg["osl.loadcell_bus"]),
                           offline=off)
        lo, hi = float(cfg["sensors.lidar.min_m"]), float(cfg["sensors.lidar.max_m"])
        kind = str(cfg["osl.lidar"])
        self.lidar: RangeSensor
        if kind == "none":
            self.lidar = FedRange(lo, hi)               # never fed: every reading invalid
        else:
            self.lidar = LidarLiteV3HP(bus=int(cfg["osl.lidar_bus"]), address=int(cfg["osl.lidar_address"]),
                                       min_m=lo, max_m=hi, offline=off)

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        for a in self.actuators.values():
            a.start()
        for e in self.encoders.values():
            e.start()
        self.imu.start()
        self.loadcell.start()
        if not self.offline:
            self.loadcell.calibrate()
        self.lidar.start()

    def stop(self) -> None:
        for d in (*self.actuators.values(), *self.encoders.values(), self.imu, self.loadcell, self.lidar):
            try:
                d.stop()
            except Exception:  # noqa: BLE001 - release every device even when one fails
                pass

    # ------------------------------------------------------------ one tick
    def read(self) -> Readings:
        ak, aa = self.actuators["knee"], self.actuators["ankle"]
        ek, ea = self.encoders["knee"], self.encoders["ankle"]
        for d in (ak, aa, ek, ea, self.imu, self.loadcell):
            d.update()
        imu = self.imu
        if isinstance(imu, LordMicrostrainIMU):
            # the SDK's Lord class reports no gyro (gyro_* are 0 with a warning): its filter's rates
            d = imu.data
            gyro = (d["estAngularRateX"], d["estAngularRateY"], d["estAngularRateZ"])
        else:
            gyro = (imu.gyro_x, imu.gyro_y, imu.gyro_z)
        lc = self.loadcell
        rng = self.lidar.read()
        return Readings(knee_enc_rad=ek.position, ankle_enc_rad=ea.position,
                        knee_motor_rad=ak.output_position, ankle_motor_rad=aa.output_position,
                        knee_current_ma=ak.motor_current, ankle_current_ma=aa.motor_current,
                        acc=(imu.acc_x, imu.acc_y, imu.acc_z), gyro=gyro, force=(lc.fx, lc.fy, lc.fz),
                        moment=(lc.mx, lc.my, lc.mz), range_raw_m=rng.range_m if rng.valid else None,
                        extra={"range": rng})

    def feed(self, r: Readings) -> None:
        """Offline: the readings the devices give on the next :meth:`read`."""
        if not self.offline:
            raise RuntimeError("LegDevices.feed: only offline")
        self.actuators["knee"].feed(r.knee_motor_rad, r.knee_current_ma)
        self.actuators["ankle"].feed(r.ankle_motor_rad, r.ankle_current_ma)
        self.encoders["knee"].feed(r.knee_enc_rad)
        self.encoders["ankle"].feed(r.ankle_enc_rad)
        self.imu.feed(r.acc, r.gyro)
        self.loadcell.feed(r.force, r.moment)
        self.lidar.feed(r.range_raw_m)

    # ------------------------------------------------------------ commands
    def impedance(self, joint: str, output_rad: float, k_nm_per_rad: float, b_nms_per_rad: float) -> None:
        """The SDK's position control with impedance gains: set-point (rad, after the gear) and k, b."""
        if not all(math.isfinite(v) for v in (output_rad, k_nm_per_rad, b_nms_per_rad)):
            raise ValueError(f"{joint}: non-finite impedance command")     # callers never get here
        a = self.actuators[joint]
        if a.mode != CONTROL_MODES.IMPEDANCE:
            a.set_control_mode(CONTROL_MODES.IMPEDANCE)
        a.set_output_impedance(k=k_nm_per_rad, b=b_nms_per_rad)
        a.set_output_position(output_rad)

    def home_motor(self, joint: str, output_rad_now: float) -> None:
        """Align the actuator's zero so that its output position reads ``output_rad_now`` (the joint
        encoder's angle, in the actuator's sense): absolute joint encoders make homing a read."""
        a = self.actuators[joint]
        a.set_motor_zero_position(a.motor_position + a.motor_zero_position - output_rad_now * a.gear_ratio)
