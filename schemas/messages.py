"""Message types of the topic map, contract v1 (ARCHITECTURE.md).

msgspec Structs, JSON on the wire and in MCAP.  Units are in each field's
description, which the exported JSON Schemas carry (``schemas/jsonschema``).
Times ``t`` are seconds of rig time; positions metres ``[x, y, z]`` with z up
and x forward; angles degrees; knee flexion and ankle dorsiflexion positive.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec

from schemas import resolution as R

S = msgspec.Meta  # short alias for field metadata


def _f(desc: str, res: str | None = None, **kw) -> S:
    """A field's metadata; ``res`` names its quantity in :data:`schemas.resolution.TABLE`, whose
    resolution the description then states (and :func:`resolution_fields` lists)."""
    if res is None:
        return msgspec.Meta(description=desc, **kw)
    return msgspec.Meta(description=f"{desc}; {R.TABLE[res].text()}", extra={"resolution": res}, **kw)


T = Annotated[float, _f("rig time, s", "time")]
Vec3 = Annotated[list[float], _f("position [x, y, z], m", min_length=3, max_length=3)]
TruthVec3 = Annotated[list[float], _f("position [x, y, z], m", "truth_position", min_length=3, max_length=3)]
EstVec3 = Annotated[list[float], _f("position [x, y, z], m", "est_position", min_length=3, max_length=3)]
Controller = Literal["minjerk", "reactive", "none"]


class Msg(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    """Base of every message."""


# ---------------------------------------------------------------- sensors
class Imu(Msg):
    """sensors/imu, 1 kHz: thigh IMU in its own frame."""
    t: T
    gyro: Annotated[list[float], _f("angular rate [x, y, z] in the IMU frame, rad/s", "gyro", min_length=3, max_length=3)]
    accel: Annotated[list[float], _f("specific force [x, y, z] in the IMU frame, m/s²", "accel", min_length=3, max_length=3)]
    saturated: Annotated[bool, _f("any axis at its range limit")] = False


class Lidar(Msg):
    """sensors/lidar, 1 kHz: 1-D LIDAR on the thigh."""
    t: T
    range_m: Annotated[float, _f("measured beam length, m (0 when not valid)", "lidar_range")]
    valid: Annotated[bool, _f("false on dropout or out of range")]


class Joints(Msg):
    """sensors/joints, 1 kHz: prosthesis encoders."""
    t: T
    knee_deg: Annotated[float, _f("knee angle, deg, flexion positive", "encoder_angle")]
    knee_vel_dps: Annotated[float, _f("knee velocity, deg/s", "encoder_velocity")]
    ankle_deg: Annotated[float, _f("ankle angle, deg, dorsiflexion positive", "encoder_angle")]
    ankle_vel_dps: Annotated[float, _f("ankle velocity, deg/s", "encoder_velocity")]


class Load(Msg):
    """sensors/load, 1 kHz: prosthesis load cell (ground reaction force)."""
    t: T
    force_n: Annotated[list[float], _f("force [x, y, z] on the foot from the ground, N", "load", min_length=3, max_length=3)]


class SensorFrame(Msg):
    """sensors/frame, 1 kHz: one tick's IMU, LIDAR, encoders and load cell, sampled together.

    What a prosthesis controller reads each tick, and what the live lab sends: one message per
    tick instead of four.  Its fields are those of Imu, Lidar (``valid`` → ``lidar_valid``),
    Joints and Load; :func:`schemas.batching.frame_parts` splits it into them.
    """
    t: T
    gyro: Annotated[list[float], _f("angular rate [x, y, z] in the IMU frame, rad/s", "gyro", min_length=3, max_length=3)]
    accel: Annotated[list[float], _f("specific force [x, y, z] in the IMU frame, m/s²", "accel", min_length=3, max_length=3)]
    range_m: Annotated[float, _f("measured LIDAR beam length, m (0 when not valid)", "lidar_range")]
    lidar_valid: Annotated[bool, _f("false on LIDAR dropout or out of range")]
    knee_deg: Annotated[float, _f("knee angle, deg, flexion positive", "encoder_angle")]
    knee_vel_dps: Annotated[float, _f("knee velocity, deg/s", "encoder_velocity")]
    ankle_deg: Annotated[float, _f("ankle angle, deg, dorsiflexion positive", "encoder_angle")]
    ankle_vel_dps: Annotated[float, _f("ankle velocity, deg/s", "encoder_velocity")]
    force_n: Annotated[list[float], _f("force [x, y, z] on the foot from the ground, N", "load", min_length=3, max_length=3)]
    saturated: Annotated[bool, _f("any IMU axis at its range limit")] = False


class SensorBatch(Msg):
    """sensors/batch, 100 Hz: the frames since the last batch, oldest first (the recorder's full-rate sensors)."""
    t: Annotated[float, _f("rig time of the newest frame, s", "time")]
    frames: Annotated[list[SensorFrame], _f("consecutive sensor frames, oldest first")]


# ---------------------------------------------------------------- gait and truth
GaitEventKind = Literal["toe_off", "heel_strike", "toe_strike", "stance_anchor"]


class GaitEvent(Msg):
    """gait/events, on event."""
    t: T
    kind: Annotated[GaitEventKind, _f("event kind")]
    swing: Annotated[int, _f("swing index (the swing that starts at toe_off / ends at strike)")]
    controller: Annotated[Controller, _f("controller of that swing")]


class TruthLeg(Msg):
    """truth/leg, 1 kHz: simulator ground truth, world frame, ground at z = 0 (the paper's Vicon)."""
    t: T
    phase: Annotated[Literal["stance", "swing"], _f("gait phase")]
    swing: Annotated[int, _f("current or last swing index")]
    controller: Controller
    hip: TruthVec3
    knee: TruthVec3
    ankle: TruthVec3
    heel: TruthVec3
    toe: TruthVec3
    thigh_angle_deg: Annotated[float, _f("global thigh angle, deg, flexion positive", "truth_angle")]
    hip_height_m: Annotated[float, _f("hip joint height above ground, m", "truth_position")]
    knee_deg: Annotated[float, _f("true knee angle, deg", "truth_angle")]
    ankle_deg: Annotated[float, _f("true ankle angle, deg", "truth_angle")]
    grf_n: Annotated[list[float], _f("true ground reaction force on the foot, N", "truth_force", min_length=3, max_length=3)]
    q: Annotated[list[float], _f("true thigh IMU orientation (w, x, y, z)", "truth_quat", min_length=4, max_length=4)] = msgspec.field(default_factory=lambda: [1.0, 0.0, 0.0, 0.0])


class TruthBatch(Msg):
    """truth/batch, 100 Hz: the ground-truth samples since the last batch, oldest first."""
    t: Annotated[float, _f("rig time of the newest sample, s", "time")]
    samples: Annotated[list[TruthLeg], _f("consecutive truth samples, oldest first")]


class TruthTrip(Msg):
    """truth/trips, on event: a premature ground contact in swing, by the controller-independent detector."""
    t: T
    swing: int
    controller: Controller
    kind: Annotated[Literal["scuff", "toe_strike"], _f("scuff in swing, or landing on the toe")]
    point: Annotated[Literal["toe", "heel"], _f("the foot point that touched")]
    impulse_ns: Annotated[float, _f("contact impulse, N·s", "truth_impulse")]
    position: Annotated[list[float], _f("where it happened, world frame, m", "truth_position")] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])


# ---------------------------------------------------------------- estimate
class EstimateLeg(Msg):
    """estimate/leg, 1 kHz: EKF pose in the estimator's step frame (toe of the last stance at the origin)."""
    t: T
    q: Annotated[list[float], _f("IMU orientation (w, x, y, z)", "est_quat", min_length=4, max_length=4)]
    p: Annotated[list[float], _f("IMU position, m", "est_position", min_length=3, max_length=3)]
    v: Annotated[list[float], _f("IMU velocity, m/s", "est_velocity", min_length=3, max_length=3)]
    hip: EstVec3
    knee: EstVec3
    ankle: EstVec3
    heel: EstVec3
    toe: EstVec3
    thigh_angle_deg: Annotated[float, _f("global thigh angle, deg, flexion positive", "est_angle")]
    hip_height_m: Annotated[float, _f("hip height above ground, m", "est_position")]
    cov_diag: Annotated[list[float], _f("diagonal of the state covariance [q(4), p(3) m², v(3) (m/s)²]", "est_cov",
                                        min_length=10, max_length=10)]
    phase: Annotated[Literal["stance", "swing"], _f("phase the estimator uses")] = "swing"
    knee_deg: Annotated[float, _f("encoder knee angle used, deg", "est_angle")] = 0.0
    ankle_deg: Annotated[float, _f("encoder ankle angle used, deg", "est_angle")] = 0.0
    lidar_used: Annotated[bool, _f("the LIDAR update was applied at this step")] = False
    sensor_t: Annotated[float, _f("rig time of the newest sensor sample used, s", "time")] = 0.0
    knee_vel_dps: Annotated[float, _f("encoder knee velocity used, deg/s", "encoder_velocity")] = 0.0
    ankle_vel_dps: Annotated[float, _f("encoder ankle velocity used, deg/s", "encoder_velocity")] = 0.0


class EstimateBatch(Msg):
    """estimate/batch, 100 Hz: every estimate since the last batch, oldest first.

    The live lab's pose stream: the newest sample is the pose of the tick the batch was sent
    on, so the planner and the predictor get a fresh pose at the rate they work at, and the
    recorder every sample at 1 kHz.
    """
    t: Annotated[float, _f("rig time of the newest sample, s", "time")]
    samples: Annotated[list[EstimateLeg], _f("consecutive estimates, oldest first")]


# ---------------------------------------------------------------- prediction
class PredictHip(Msg):
    """predict/hip, 100 Hz in swing: conditioned GP forecast over the rest of the swing."""
    t: T
    swing_time: Annotated[float, _f("time since toe-off, s", "time")]
    horizon_s: Annotated[list[float], _f("forecast sample times, swing time, s", "time")]
    thigh_angle_deg: Annotated[list[float], _f("forecast mean thigh angle, deg", "est_angle")]
    thigh_angle_std: Annotated[list[float], _f("forecast std of thigh angle, deg", "est_angle")]
    hip_height_m: Annotated[list[float], _f("forecast mean hip height, m", "est_position")]
    hip_height_std: Annotated[list[float], _f("forecast std of hip height, m", "est_position")]
    swing: Annotated[int, _f("swing index")] = 0
    n_conditioning: Annotated[int, _f("measured samples conditioned on (at most 10)")] = 0
    cond_time_s: Annotated[list[float], _f("swing times of the conditioning samples, s", "time")] = msgspec.field(default_factory=list)
    cond_thigh_angle_deg: Annotated[list[float], _f("conditioning thigh angles, deg", "est_angle")] = msgspec.field(default_factory=list)
    cond_hip_height_m: Annotated[list[float], _f("conditioning hip heights, m", "est_position")] = msgspec.field(default_factory=list)
    stale: Annotated[bool, _f("the pose feeding this forecast was late")] = False
    note: Annotated[str, _f("why the forecast is degraded, if it is")] = ""
    sensor_t: Annotated[float, _f("rig time of the newest sensor sample behind it, s", "time")] = 0.0
    hip_height_prior_m: Annotated[list[float], _f("unconditioned GP mean hip height at horizon_s, m "
                                                  "(empty if not sent)", "est_position")] = msgspec.field(default_factory=list)


# ---------------------------------------------------------------- planning
class Spline(Msg):
    """A piecewise quintic in swing time: on [knots[i], knots[i+1]] with τ = (t − knots[i]) / (knots[i+1] − knots[i]),
    angle = Σ_k coeffs[i][k] τ^k, deg."""
    knots_s: Annotated[list[float], _f("segment boundaries, swing time, s", "time")]
    coeffs: Annotated[list[list[float]], _f("per segment, 6 coefficients of τ^0..τ^5, deg", "plan_coeff")]


PlanStatus = Literal["ok", "reused", "soft", "fallback_minjerk", "stale_pose", "minjerk"]


class PlanTrajectory(Msg):
    """plan/trajectory, 100 Hz in swing."""
    t: T
    swing: int
    controller: Controller
    status: Annotated[PlanStatus, _f("ok, reused (QP failed, last valid kept), soft (slack used), "
                                     "fallback_minjerk / stale_pose (safety fallback), minjerk (baseline)")]
    knee: Spline
    ankle: Spline
    solve_ms: Annotated[float, _f("planner cycle time, ms", "duration_ms")]
    swing_time: Annotated[float, _f("swing time at which this plan starts, s", "time")] = 0.0
    swing_duration_s: Annotated[float, _f("planned swing duration, s", "time")] = 0.0
    qp_failures: Annotated[int, _f("cumulative QP failures")] = 0
    fallbacks: Annotated[int, _f("cumulative safety fallbacks")] = 0
    sensor_t: Annotated[float, _f("rig time of the newest sensor sample behind it, s", "time")] = 0.0
    mode: Annotated[str, _f("planner mode")] = ""
    forecast_age_s: Annotated[float, _f("rig time from the hip forecast's conditioning pose to this plan's tick, s: "
                                        "0 when it planned on its own tick's forecast, > 0 when the bounded wait for "
                                        "it ran out (planner.forecast_wait_ms) and the newest one was used")] = 0.0


OptFloat = float | None  # JSON has no NaN: an absent bound is null on the wire


class JointBounds(Msg):
    """Bounds and regions of one joint at the planner's sample times, deg; null where a bound is absent."""
    toe_lower: Annotated[list[OptFloat], _f("toe clearance bound, lower, deg", "est_angle")]
    toe_upper: Annotated[list[OptFloat], _f("toe clearance bound, upper, deg", "est_angle")]
    heel_lower: Annotated[list[OptFloat], _f("heel clearance bound, lower, deg", "est_angle")]
    heel_upper: Annotated[list[OptFloat], _f("heel clearance bound, upper, deg", "est_angle")]
    region_lower: Annotated[list[list[OptFloat]], _f("per region, lower bound at each sample (null outside)", "est_angle")]
    region_upper: Annotated[list[list[OptFloat]], _f("per region, upper bound at each sample (null outside)", "est_angle")]
    path: Annotated[list[int], _f("indices of the regions on the Dijkstra path")]
    lower: Annotated[list[OptFloat], _f("bound applied in the QP, lower, deg", "est_angle")]
    upper: Annotated[list[OptFloat], _f("bound applied in the QP, upper, deg", "est_angle")]


class PlanBounds(Msg):
    """plan/bounds, 100 Hz in swing: what the planner saw, for the dashboard (Fig. 4)."""
    t: T
    sample_s: Annotated[list[float], _f("sample times, swing time, s", "time")]
    knee: JointBounds
    ankle: JointBounds
    swing: int = 0
    minjerk_knee_deg: Annotated[list[float], _f("minimum-jerk reference at the samples, deg", "est_angle")] = msgspec.field(default_factory=list)
    minjerk_ankle_deg: Annotated[list[float], _f("minimum-jerk reference at the samples, deg", "est_angle")] = msgspec.field(default_factory=list)


# ---------------------------------------------------------------- the leg's safety (OSL source)
LegSafetyState = Literal["homing", "walking", "passive", "hold", "estop"]


class LegSafetyEvent(Msg):
    """safety/leg, on change: the Open Source Leg's safety mode (services/acquisition/osl/safety.py)."""
    t: T
    state: Annotated[LegSafetyState, _f("mode the joints are driven in from this tick on")]
    fault: Annotated[str, _f("why: nan_sensor, frozen_encoder, over_current, lost_lab, estop source, reset; "
                             "empty when none")] = ""
    detail: str = ""
    detected_t: Annotated[float, _f("rig time the fault's rule fired, s")] = 0.0
    safe_t: Annotated[float, _f("rig time the first command of this mode went to the actuators, s")] = 0.0


# ---------------------------------------------------------------- params and status
class ParamSet(Msg):
    """params/{service}/set: a request to change one key (from an authorised dashboard session)."""
    request_id: str
    key: str
    value: Annotated[Any, _f("new value in configuration units")]
    issued_at: Annotated[float, _f("wall-clock time of the request, s since epoch")]
    session: Annotated[str, _f("dashboard session id")] = ""
    signature: Annotated[str, _f("hex HMAC-SHA256 of the request by the target service's key")] = ""
    rig: Annotated[str, _f("rig the request is for (signed)")] = ""
    target: Annotated[str, _f("service the request is for (signed; its key signs it)")] = ""
    sender: Annotated[str, _f("who signed it, e.g. the dashboard instance (signed)")] = ""
    counter: Annotated[int, _f("per-sender counter, strictly increasing (signed; replays refused)")] = 0


class ParamAck(Msg):
    request_id: str
    key: str
    ok: bool
    reason: str = ""
    value: Any = None


class ParamState(Msg):
    """params/{service}: the values in force, published on change; the queryable returns the same."""
    service: str
    values: Annotated[dict[str, Any], _f("every key the service owns, value in force")]
    ack: ParamAck | None = None
    wall_time: float = 0.0


class Status(Msg):
    """status/{service}, 2 Hz heartbeat."""
    service: str
    t: Annotated[float | None, _f("rig time of the newest input, s (null before any input)")]
    wall_time: Annotated[float, _f("wall clock, s since epoch")]
    rate_hz: Annotated[float, _f("achieved loop or message rate, Hz")]
    lateness_ms: Annotated[float, _f("loop lateness p99 over the last heartbeat period, ms")]
    drops: Annotated[int, _f("payloads dropped (undecodable or invalid), cumulative")]
    last_error: str = ""
    state: Annotated[str, _f("ok, degraded, fallback, error")] = "ok"
    counters: Annotated[dict[str, float], _f("service-specific counters (published counts per topic, rejections, …)")] = msgspec.field(default_factory=dict)
    pid: int = 0


class AuditEntry(Msg):
    """audit/{source}: one line of the always-on audit log (also appended to the state folder's audit.jsonl)."""
    wall_time: Annotated[float, _f("wall clock, s since epoch")]
    source: Annotated[str, _f("process that wrote it: dashboard, planning, recorder, cli, ...")]
    event: Annotated[str, _f("login, login_failed, logout, idle_logout, lockout, param_set, record_start, "
                             "record_stop, role_change, user_add, user_revoke, origin_refused")]
    ok: Annotated[bool, _f("accepted (true) or refused (false)")] = True
    reason: Annotated[str, _f("why refused, or what happened")] = ""
    actor: Annotated[str, _f("account name (or 'passcode' in demo mode, or the request's sender)")] = ""
    role: Annotated[str, _f("the actor's role at the time")] = ""
    address: Annotated[str, _f("source address of the browser")] = ""
    rig: str = ""
    key: Annotated[str, _f("parameter key, for param_set")] = ""
    old: Annotated[Any, _f("value before, for param_set")] = None
    new: Annotated[Any, _f("value asked for (refused) or in force after (accepted)")] = None
    request_id: str = ""


# ---------------------------------------------------------------- recorder (recorded with a schema too)
class RecorderState(Msg):
    """recorder/state, on change and 2 Hz: what the recorder is doing (``recorder/control`` is a ParamSet)."""
    recording: bool = False
    session: str = ""
    notes: str = ""
    path: Annotated[str, _f("file being written (or the last one)")] = ""
    messages: Annotated[int, _f("messages written to it")] = 0
    bytes: Annotated[int, _f("its size on disk, bytes")] = 0
    started_wall: Annotated[float, _f("wall clock at start, s since epoch")] = 0.0
    error: str = ""
    last_request: Annotated[str, _f("request_id of the last control request")] = ""
    last_ok: bool = True
    last_reason: str = ""
    wall_time: Annotated[float, _f("wall clock, s since epoch")] = 0.0
    free_gb: Annotated[float, _f("free space of the recordings folder, GB (10^9 bytes); -1 if unknown")] = -1.0
    warning: Annotated[str, _f("free space below recorder.min_free_gb / 0.8 (empty otherwise)")] = ""


class RawJson(Msg):
    """A key outside the topic map, recorded as received: any JSON object."""


def resolution_fields(types=None):
    """``(Struct, field, quantity)`` for every field whose metadata names a resolution (``_f(..., res)``),
    over this module's message types (or ``types``)."""
    import typing

    if types is None:
        types = [v for v in globals().values() if isinstance(v, type) and issubclass(v, Msg) and v is not Msg]
    out = []
    for tp in types:
        hints = typing.get_type_hints(tp, include_extras=True)
        for name in tp.__struct_fields__:
            for meta in getattr(hints[name], "__metadata__", ()):
                q = (getattr(meta, "extra", None) or {}).get("resolution")
                if q:
                    out.append((tp, name, q))
    return out
