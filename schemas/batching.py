"""Frames and batches of the live path back into the per-sample messages of contract v1 (pure).

The live lab sends a tick's sensors as one ``sensors/frame`` and the 1 kHz streams that no
consumer needs within a millisecond as 10-sample batches (``schemas/topics.py``).  Readers
of recordings (``analyze``, ``train-gp``, ``tune-ekf``, replay) still ask for ``sensors/imu`` …
``estimate/leg``: :func:`expand` gives them, one message per sample with its own ``t``.
"""
from __future__ import annotations

from typing import Any, Iterable, Iterator

from schemas import messages as m
from schemas.topics import CARRIED_BY


def frame_parts(f: m.SensorFrame) -> tuple[m.Imu, m.Lidar, m.Joints, m.Load]:
    """The v1 sensor messages of one frame."""
    t = f.t
    return (m.Imu(t=t, gyro=f.gyro, accel=f.accel, saturated=f.saturated),
            m.Lidar(t=t, range_m=f.range_m, valid=f.lidar_valid),
            m.Joints(t=t, knee_deg=f.knee_deg, knee_vel_dps=f.knee_vel_dps, ankle_deg=f.ankle_deg,
                     ankle_vel_dps=f.ankle_vel_dps),
            m.Load(t=t, force_n=f.force_n))


_PARTS = ("sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load")


def expand(name: str, msg: Any, want: set[str] | None = None) -> Iterator[tuple[str, Any]]:
    """``(name, msg)`` per sample of a batch or frame (only names in ``want``, if given); any other
    message as it is.  Samples come oldest first."""
    if isinstance(msg, m.SensorBatch):
        for f in msg.frames:
            yield from expand("sensors/frame", f, want)
        return
    if isinstance(msg, m.SensorFrame):
        if want is None or name in want:
            yield "sensors/frame", msg
        if want is None or not want.isdisjoint(_PARTS):
            for n, part in zip(_PARTS, frame_parts(msg)):
                if want is None or n in want:
                    yield n, part
        return
    if isinstance(msg, m.TruthBatch):
        if want is None or "truth/leg" in want:
            for s in msg.samples:
                yield "truth/leg", s
        return
    if isinstance(msg, m.EstimateBatch):
        if want is None or "estimate/leg" in want:
            for s in msg.samples:
                yield "estimate/leg", s
        return
    if want is None or name in want:
        yield name, msg


def sources(names: Iterable[str]) -> set[str]:
    """The names to read so that :func:`expand` can give ``names``: each name and its carrier."""
    out = set()
    for n in names:
        out.add(n)
        if n in CARRIED_BY:
            out.add(CARRIED_BY[n])
    return out


class FrameAssembler:
    """Frames from the v1 per-sample sensor messages of a tick (a recording made before frames)."""

    def __init__(self) -> None:
        self.t = None
        self.parts: dict[str, Any] = {}

    def add(self, name: str, msg: Any) -> m.SensorFrame | None:
        """A v1 sensor message; the frame once its tick's four are in (a tick short of one is dropped)."""
        if msg.t != self.t:
            self.t, self.parts = msg.t, {}
        self.parts[name] = msg
        if len(self.parts) < 4:
            return None
        p, self.parts = self.parts, {}
        imu, lid, j, ld = (p.get(n) for n in _PARTS)
        if imu is None or lid is None or j is None or ld is None:
            return None
        return m.SensorFrame(t=imu.t, gyro=imu.gyro, accel=imu.accel, saturated=imu.saturated,
                             range_m=lid.range_m, lidar_valid=lid.valid, knee_deg=j.knee_deg,
                             knee_vel_dps=j.knee_vel_dps, ankle_deg=j.ankle_deg, ankle_vel_dps=j.ankle_vel_dps,
                             force_n=ld.force_n)


SENSOR_PARTS = _PARTS


def is_batch(name: str) -> bool:
    return name in _CARRIERS


_CARRIERS = frozenset(CARRIED_BY.values())
