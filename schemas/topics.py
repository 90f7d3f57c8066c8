"""The topic map as code: the one place that builds key expressions ``swingsafe/{rig}/{group}/{name}``.

Contract v1 (ARCHITECTURE.md) extended for the live path.  The per-sample topics of v1 keep
their names, types and meaning; in the live lab and in recordings they travel as

* ``sensors/frame`` (1 kHz): one tick's IMU, LIDAR, encoders and load cell in one message, for
  the estimator, the only consumer that needs each sample within a millisecond;
* 10-sample batches at 100 Hz (``sensors/batch``, ``truth/batch``, ``estimate/batch``) for
  everyone else: the planner and the predictor (the newest sample is the tick's), the
  dashboard and the recorder.

``CARRIED_BY`` says which message carries a v1 topic; :func:`schemas.batching.expand` turns a
recorded batch back into the v1 per-sample messages, each with its own ``t``, so readers of
recordings see ``sensors/imu`` … ``estimate/leg`` as before.  ``sensors/frame`` itself is not
recorded (``recorded=False``): ``sensors/batch`` holds the same frames.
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
    recorded: bool = True   # the recorder subscribes to it (False: another topic carries the same data)

    def key(self, rig: str = DEFAULT_RIG) -> str:
        return key(rig, self.name)


TOPICS: dict[str, Topic] = {t.name: t for t in [
    Topic("sensors/imu", m.Imu, 1000, True),
    Topic("sensors/lidar", m.Lidar, 1000, True),
    Topic("sensors/joints", m.Joints, 1000, True),
    Topic("sensors/load", m.Load, 1000, True),
    Topic("sensors/frame", m.SensorFrame, 1000, True, recorded=False),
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
]}

# v1 per-sample topic → the live message that carries it (its samples, at their own t)
CARRIED_BY: dict[str, str] = {
    "sensors/imu": "sensors/batch", "sensors/lidar": "sensors/batch", "sensors/joints": "sensors/batch",
    "sensors/load": "sensors/batch", "sensors/frame": "sensors/batch",
    "truth/leg": "truth/batch", "estimate/leg": "estimate/batch",
}
BATCH_SAMPLES = 10          # samples per batch: 1 kHz streams go out at 100 Hz

# what the recorder takes besides the recorded topics of the map
RECORDED_PATTERNS = ("status/*", "params/**", "recorder/**", "audit/*")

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


def recorded_names() -> list[str]:
    """Names and patterns (after ``swingsafe/{rig}/``) that the recorder subscribes to: ``group/**`` for
    each group of the map (so a key added to a group is recorded too), except that a group holding
    a topic that is not recorded (``sensors``) is taken topic by topic, which spares the recorder
    the 1 kHz ``sensors/frame`` that ``sensors/batch`` already holds."""
    groups: dict[str, list[Topic]] = {}
    for t in TOPICS.values():
        groups.setdefault(t.name.split("/", 1)[0], []).append(t)
    out = []
    for g, ts in groups.items():
        if all(t.recorded for t in ts):
            out.append(f"{g}/**")
        else:
            out += [t.name for t in ts if t.recorded]
    return out + [p for p in RECORDED_PATTERNS if p.split("/", 1)[0] not in groups]


def is_recorded(key_or_name: str) -> bool:
    """Whether the recorder keeps this key (``swingsafe/sim0/sensors/frame``) or name: everything
    but the topics another message carries the same data in (``recorded=False``)."""
    name = split_key(key_or_name)[1] if key_or_name.startswith(ROOT + "/") else key_or_name
    t = TOPICS.get(name)
    return t is None or t.recorded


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
