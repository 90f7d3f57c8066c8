"""1-D range sensors (the thigh LIDAR) behind a small interface of their own, with offline forms.

The Open Source Leg SDK has no distance sensor, so SwingSafe brings one driver here, in the
SDK's manner (start/stop/update, ``offline=True``):

* :class:`LidarLiteV3HP`: Garmin LIDAR-Lite v3HP on I2C (``smbus2``), 1 cm resolution, up to
  ~1 kHz.  Each :meth:`~RangeSensor.read` is non-blocking: it takes the measurement started on
  the previous tick (if the sensor is no longer busy) and starts the next one, so the 1 kHz loop
  never waits on the bus for more than one short transaction.
* :class:`FedRange`: the offline form, fed one raw reading per tick (a recording, a test).

The one validity rule (:func:`validated`) is the simulated sensor's
(:mod:`services.acquisition.sensors`): a reading that is missing (dropout, sensor busy, no
return, a bus error), not finite or outside ``[min_m, max_m]`` becomes ``valid = False`` with
``range_m = 0`` (JSON has no NaN).  The paper's sensor, the SICK OD1000, is the reference for
the range and noise defaults (``sensors.lidar.*``); how to add another sensor is in
``services/acquisition/osl/README.md``.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Callable, NamedTuple

INVALID_RANGE_M = 0.0


class RangeReading(NamedTuple):
    range_m: float       # m, 0 when not valid
    valid: bool


NO_RETURN = RangeReading(INVALID_RANGE_M, False)


def validated(raw_m: float | None, min_m: float, max_m: float) -> RangeReading:
    """The validity rule shared with the simulated sensor: finite and within [min_m, max_m]."""
    try:
        r = float(raw_m)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return NO_RETURN
    if not math.isfinite(r) or not (min_m <= r <= max_m):
        return NO_RETURN
    return RangeReading(r, True)


class RangeSensor(ABC):
    """One 1-D range sensor: :meth:`read` once per tick, never blocking for long."""

    def __init__(self, min_m: float, max_m: float):
        if not (0.0 <= min_m < max_m):
            raise ValueError(f"range sensor: need 0 <= min_m < max_m, got {min_m}, {max_m}")
        self.min_m, self.max_m = float(min_m), float(max_m)
        self.n_reads = self.n_invalid = 0

    def start(self) -> None:
        """Open the device."""

    def stop(self) -> None:
        """Release the device (idempotent)."""

    @abstractmethod
    def _raw(self) -> float | None:
        """This tick's raw distance, m, or None (no new measurement, no return, bus error)."""

    def read(self) -> RangeReading:
        self.n_reads += 1
        r = validated(self._raw(), self.min_m, self.max_m)
        if not r.valid:
            self.n_invalid += 1
        return r

    def __enter__(self) -> "RangeSensor":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class FedRange(RangeSensor):
    """The offline form: whatever was fed for this tick (None = a dropout)."""

    def __init__(self, min_m: float, max_m: float):
        super().__init__(min_m, max_m)
        self._next: float | None = None

    def feed(self, raw_m: float | None) -> None:
        self._next = raw_m

    def _raw(self) -> float | None:
        r, self._next = self._next, None
        return r


class LidarLiteV3HP(RangeSensor):
    """Garmin LIDAR-Lite v3HP over I2C (register map of its operation manual, rev. 0).

    ``ACQ_COMMAND`` (0x00) ← 0x04 starts a measurement with receiver bias correction;
    ``STATUS`` (0x01) bit 0 is *busy*, bit 3 *invalid signal* (no peak detected);
    ``FULL_DELAY`` (0x0f high, 0x10 low) is the distance in centimetres.  ``offline=True`` opens
    no bus and reads no return until :meth:`feed` gives one (the SDK's offline convention).
    """

    ADDRESS = 0x62
    ACQ_COMMAND, STATUS, FULL_DELAY_HIGH = 0x00, 0x01, 0x0F
    MEASURE_WITH_BIAS = 0x04
    BUSY, INVALID_SIGNAL = 0x01, 0x08

    def __init__(self, bus: int = 1, address: int = ADDRESS, min_m: float = 0.05, max_m: float = 6.0,
                 offline: bool = False, smbus_factory: Callable[[int], object] | None = None):
        super().__init__(min_m, max_m)
        self.bus_number, self.address, self.offline = int(bus), int(address), bool(offline)
        self._factory = smbus_factory
        self._bus = None
        self._fed = FedRange(min_m, max_m) if offline else None
        self._pending = False         # a measurement was started and not read yet
        self.n_bus_errors = 0

    def feed(self, raw_m: float | None) -> None:
        if self._fed is None:
            raise RuntimeError("LidarLiteV3HP.feed: only in offline mode")
        self._fed.feed(raw_m)

    def start(self) -> None:
        if self.offline or self._bus is not None:
            return
        if self._factory is None:
            from smbus2 import SMBus

            self._factory = SMBus
        self._bus = self._factory(self.bus_number)
        self._trigger()

    def stop(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None and hasattr(bus, "close"):
            bus.close()

    def _trigger(self) -> None:
        self._bus.write_byte_data(self.address, self.ACQ_COMMAND, self.MEASURE_WITH_BIAS)
        self._pending = True

    def _raw(self) -> float | None:
        if self.offline:
            return self._fed._raw()
        if self._bus is None:
            return None
        try:
            if not self._pending:
                self._trigger()
                return None
            status = self._bus.read_byte_data(self.address, self.STATUS)
            if status & self.BUSY:
                return None            # not ready within the tick: a dropout, read it next tick
            hi, lo = self._bus.read_i2c_block_data(self.address, self.FULL_DELAY_HIGH, 2)
            self._trigger()
            if status & self.INVALID_SIGNAL:
                return None
            return ((hi << 8) | lo) / 100.0
        except OSError:
            # a NACK or a bus glitch: this tick's reading is lost, the next tick starts afresh
            self.n_bus_errors += 1
            self._pending = False
            return None
