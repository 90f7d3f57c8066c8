"""The topic map as code: the one place that builds key expressions ``swingsafe/{rig}/{group}/{name}``.

Contract v1 (ARCHITECTURE.md) extended for the live path.  The per-sample topics of v1 keep
their names, types and meaning; in the live lab and in recordings the 1 kHz streams travel as
10-sample batches at 100 Hz (``sensors/batch``, ``truth/batch``, ``estimate/batch``), each sent on
the tick of its newest sample (on the rig's 10 ms grid, and before each gait event):

* a message costs each process on its path a fixed ~0.1 ms of CPU to put, route and deliver,
  whatever it carries (``bench/bench_bus.py``), so ten samples in one message cost a tenth;
* nobody needs each sample within a millisecond: the planner and the predictor work at 100 Hz
  and get the tick's pose as the newest sample of its batch; the dashboard draws at 40 Hz.

The sensors of one tick are one :class:`~schemas.messages.SensorFrame` (IMU, LIDAR, encoders and
load cell, sampled together, as a prosthesis controller reads them).  ``CARRIED_BY`` says which
message carries a v1 topic; :func:`schemas.batching.expand` turns a recorded batch back into the
v1 per-sample messages (and frames), each with its own ``t``, so readers of recordings see
``sensors/imu`` … ``estimate/leg`` as before.
"""
from __future__ import annotations

from dataclasses import dataclass

from schemas import messages as m

ROOT = "swingsafe"
DEFAULT_RIG = "sim0"


@dataclass(frozen=True)
class Topic:
    name: str          # after swingsafe/{rig}/, e.g. "sensors/imu"
    type: type         # the msgspec Struct it carries
    rate_hz: float     # nominal rate; 0 = on event
    reliable: bool     # control topics: reliable, blocking congestion control

    def key(self, rig: str = DEFAULT_RIG) -> str:
        return key(rig, self.name)


TOPICS: dict[str, Topic] = {t.name: t for t in [
    Topic("sensors/imu", m.Imu, 1000, True),
    Topic("sensors/lidar", m.Lidar, 1000, True),
    Topic("sensors/joints", m.Joints, 1000, True),
    Topic("sensors/load", m.Load, 1000, True),
    Topic("sensors/batch", m.SensorBatch, 100, True),
    Topic("gait/events", m.GaitEvent, 0, True),
    Topic("truth/leg", m.TruthLeg, 1000, True),
    Topic("truth/batch", m.TruthBatch, 100, True),
    Topic("truth/trips", m.TruthTrip, 0, True),
    Topic("estimate/leg", m.EstimateLeg, 1000, True),
    Topic("estimate/batch", m.EstimateBatch, 100, True),
    Topic("predict/hip", m.PredictHip, 100, True),
    Topic("plan/trajectory", m.PlanTrajectory, 100, True),
    Topic("plan/bounds", m.PlanBounds, 100, False),
    Topic("safety/leg", m.LegSafetyEvent, 0, True),
]}

# v1 per-sample topic → the live message that carries it (its samples, at their own t)
CARRIED_BY: dict[str, str] = {
    "sensors/imu": "sensors/batch", "sensors/lidar": "sensors/batch", "sensors/joints": "sensors/batch",
    "sensors/load": "sensors/batch", "sensors/frame": "sensors/batch",
    "truth/leg": "truth/batch", "estimate/leg": "estimate/batch",
}
BATCH_SAMPLES = 10          # samples per batch: 1 kHz streams go out at 100 Hz

SERVICES = ("acquisition", "estimation", "prediction", "planning", "recorder", "dashboard")


def key(rig: str, name: str) -> str:
    """``swingsafe/{rig}/{name}``; rig ``*`` matches every rig."""
    if not rig or "/" in rig:
        raise ValueError(f"bad rig name {rig!r}")
    return f"{ROOT}/{rig}/{name}"


def status_key(rig: str, service: str) -> str:
    return key(rig, f"status/{service}")


def params_key(rig: str, service: str) -> str:
    return key(rig, f"params/{service}")


def params_set_key(rig: str, service: str) -> str:
    return key(rig, f"params/{service}/set")


def audit_key(rig: str, source: str) -> str:
    """``audit/{source}``: the audit trail of one process (:class:`schemas.messages.AuditEntry`)."""
    return key(rig, f"audit/{source}")


def liveliness_key(rig: str, service: str) -> str:
    return key(rig, f"alive/{service}")


def split_key(k: str) -> tuple[str, str]:
    """``swingsafe/sim0/sensors/imu`` → (``sim0``, ``sensors/imu``)."""
    parts = k.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not a swingsafe key: {k!r}")
    return parts[1], parts[2]


def type_for(name: str) -> type:
    """Message type for a topic name (including status/* and params/*)."""
    if name in TOPICS:
        return TOPICS[name].type
    if name.startswith("status/"):
        return m.Status
    if name.startswith("audit/"):
        return m.AuditEntry
    if name.startswith("params/") and name.endswith("/set"):
        return m.ParamSet
    if name.startswith("params/"):
        return m.ParamState
    raise KeyError(f"no topic {name!r} in the topic map")
