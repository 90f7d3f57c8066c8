"""The acquisition-source interface (light: no simulator, no pybullet), and the tick it returns.

In the manner of opensourceleg's hardware interfaces: a small ABC that a device driver (or a
simulator, or a recording) implements, usable as a context manager.  Each call of
:meth:`AcquisitionSource.read` is one tick of the controller (1 ms): it applies the command in
force, samples every sensor together and returns the :class:`Tick`.

Kept apart from :mod:`services.acquisition.source` (the simulated rig and the replay) so that the
leg's own environment (``.venv-osl``: opensourceleg, numpy < 2, no pybullet) imports only this.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable

from schemas.messages import GaitEvent, SensorFrame, TruthLeg, TruthTrip

Command = Callable[[float], tuple]      # swing time (s) → knee, knee rate, ankle, ankle rate (rad, rad/s)


@dataclass
class Tick:
    """What one tick read: the sensor frame, ground truth (sim only) and what happened."""
    t: float
    frames: list[SensorFrame] = field(default_factory=list)     # one per tick (a replay may hold more)
    truths: list[TruthLeg] = field(default_factory=list)
    events: list[GaitEvent] = field(default_factory=list)
    trips: list[TruthTrip] = field(default_factory=list)


class AcquisitionSource(ABC):
    @abstractmethod
    def read(self) -> Tick | None:
        """Run one tick with the command in force and read it; None once the source has nothing more."""

    def write_command(self, command: Command) -> None:
        """The trajectory the joints follow from the next tick on (a source without actuators ignores it)."""

    def start(self) -> None:
        """Open the device."""

    def stop(self) -> None:
        """Release the device (idempotent)."""

    def __enter__(self) -> "AcquisitionSource":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
