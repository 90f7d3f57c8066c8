"""Foxglove message types written beside the SwingSafe topics (JSON, as Foxglove's schemas define them).

Only the fields SwingSafe fills are declared; Foxglove's 3-D and Log panels take a message with
the rest absent (they default every missing field).  Field names and meanings follow the
``foxglove.SceneUpdate``, ``foxglove.FrameTransforms`` and ``foxglove.Log`` schemas (github.com/foxglove/schemas); the JSON
Schemas in ``schemas/jsonschema/`` are exported from these Structs like every other type.
"""
from __future__ import annotations

from typing import Annotated

import msgspec


def _f(desc: str) -> msgspec.Meta:
    return msgspec.Meta(description=desc)


class _Fx(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    pass


class Time(_Fx):
    sec: Annotated[int, _f("seconds")] = 0
    nsec: Annotated[int, _f("nanoseconds, 0..999999999")] = 0


class Vector3(_Fx):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class Quaternion(_Fx):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    w: float = 1.0


class Pose(_Fx):
    position: Vector3 = msgspec.field(default_factory=Vector3)
    orientation: Quaternion = msgspec.field(default_factory=Quaternion)


class Color(_Fx):
    r: float = 1.0
    g: float = 1.0
    b: float = 1.0
    a: float = 1.0


Point3 = Vector3   # Foxglove's Point3 has the same fields; one Struct serves both


class LinePrimitive(_Fx):
    type: Annotated[int, _f("0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST")] = 0
    pose: Pose = msgspec.field(default_factory=Pose)
    thickness: Annotated[float, _f("line width (m, or pixels when scale_invariant)")] = 0.02
    scale_invariant: bool = False
    points: list[Point3] = msgspec.field(default_factory=list)
    color: Color = msgspec.field(default_factory=Color)


class SpherePrimitive(_Fx):
    pose: Pose = msgspec.field(default_factory=Pose)
    size: Annotated[Vector3, _f("diameter along each axis, m")] = msgspec.field(default_factory=Vector3)
    color: Color = msgspec.field(default_factory=Color)


class TextPrimitive(_Fx):
    pose: Pose = msgspec.field(default_factory=Pose)
    billboard: bool = True
    font_size: float = 0.05
    scale_invariant: bool = False
    color: Color = msgspec.field(default_factory=Color)
    text: str = ""


class SceneEntity(_Fx):
    timestamp: Time = msgspec.field(default_factory=Time)
    frame_id: str = "world"
    id: str = ""
    lifetime: Annotated[Time, _f("0 = until replaced")] = msgspec.field(default_factory=Time)
    frame_locked: bool = False
    lines: list[LinePrimitive] = msgspec.field(default_factory=list)
    spheres: list[SpherePrimitive] = msgspec.field(default_factory=list)
    texts: list[TextPrimitive] = msgspec.field(default_factory=list)


class SceneEntityDeletion(_Fx):
    timestamp: Time = msgspec.field(default_factory=Time)
    type: Annotated[int, _f("0 MATCHING_ID, 1 ALL")] = 0
    id: str = ""


class SceneUpdate(_Fx):
    """foxglove.SceneUpdate: entities of the 3-D scene."""
    __schema_name__ = "foxglove.SceneUpdate"
    deletions: list[SceneEntityDeletion] = msgspec.field(default_factory=list)
    entities: list[SceneEntity] = msgspec.field(default_factory=list)


class FrameTransform(_Fx):
    timestamp: Time = msgspec.field(default_factory=Time)
    parent_frame_id: str = "world"
    child_frame_id: str = ""
    translation: Annotated[Vector3, _f("child origin in the parent frame, m")] = msgspec.field(default_factory=Vector3)
    rotation: Quaternion = msgspec.field(default_factory=Quaternion)


class FrameTransforms(_Fx):
    """foxglove.FrameTransforms: transforms between coordinate frames."""
    __schema_name__ = "foxglove.FrameTransforms"
    transforms: list[FrameTransform] = msgspec.field(default_factory=list)


class Log(_Fx):
    """foxglove.Log: one line of the Log panel."""
    __schema_name__ = "foxglove.Log"
    timestamp: Time = msgspec.field(default_factory=Time)
    level: Annotated[int, _f("0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL")] = 2
    message: str = ""
    name: Annotated[str, _f("process or node name")] = ""
    file: str = ""
    line: int = 0


class VizJoints(_Fx):
    """viz/joints, 100 Hz: what the layout's plots need in one flat message (written at write time from
    sensors/batch, estimate or truth, and the newest plan): measured and planned joint angles, the thigh."""
    __schema_name__ = "swingsafe.VizJoints"
    t: Annotated[float, _f("rig time of the newest sample, s")] = 0.0
    knee_deg: Annotated[float, _f("measured knee angle (encoder), deg")] = 0.0
    ankle_deg: Annotated[float, _f("measured ankle angle (encoder), deg")] = 0.0
    knee_plan_deg: Annotated[float | None, _f("the newest plan's knee angle at this time, deg (null outside a plan)")] = None
    ankle_plan_deg: Annotated[float | None, _f("the newest plan's ankle angle at this time, deg (null outside a plan)")] = None
    swing: Annotated[int, _f("swing of that plan (-1: none)")] = -1
    controller: Annotated[str, _f("controller of that plan")] = ""


LOG_INFO, LOG_WARNING = 2, 3


def stamp(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)
