"""``OSLSource``: an Open Source Leg as an :class:`~services.acquisition.source_base.AcquisitionSource`.

Each :meth:`read` is one 1 ms tick, as the simulated rig's: the SDK devices are updated and read
(:mod:`.devices`), converted to the topic map's units in one place (:mod:`.units`), the gait
phase is read from the load cell (:mod:`.phase`), the leg's safety decides the mode
(:mod:`.safety`), and the joints get this tick's command through the SDK's position control with
impedance gains (``set_output_impedance`` + ``set_output_position`` in ``IMPEDANCE`` mode).

A swing's command is the :class:`~services.acquisition.arbiter.CommandArbiter`'s (the plan, or
its own minimum-jerk swing), then the command limiter (joint and velocity limits,
``services/common/safety.py``), then the torque clamp; a NaN never reaches an actuator (the
limiter holds the last safe command, and :meth:`LegDevices.impedance` refuses one).  Safe modes
(passive, hold, e-stop) drive both joints at ``osl.safe_*`` impedance about the pose held when
the mode began.  Each mode change goes out as a ``safety/leg`` message (:attr:`safety_events`).
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

from schemas.messages import GaitEvent, LegSafetyEvent
from services.acquisition.arbiter import CommandArbiter
from services.acquisition.osl.devices import LegDevices
from services.acquisition.osl.feed import Feed
from services.acquisition.osl.lidar import NO_RETURN
from services.acquisition.osl.phase import PhaseDetector, PhaseParams
from services.acquisition.osl.safety import Health, LegSafety, SafetyParams, homing_blend, torque_clamp
from services.acquisition.osl.units import JointRate, LegUnits, frame_from_readings, joint_from_motor_deg
from services.acquisition.source_base import AcquisitionSource, Command, Tick
from services.common.safety import CommandLimiter
from services.planning.minjerk import MinJerkPlanner

DT = 0.001
R2D = 180.0 / math.pi
D2R = math.pi / 180.0


class LegState:
    """What the arbiter reads of the leg (the simulator's attributes, measured here): rig time,
    swing index, phase, controller, the last stance's duration, joint angles and rates (rad)."""

    def __init__(self) -> None:
        self.t = 0.0
        self.swing_index = 0
        self.phase = "stance"
        self.controller = "minjerk"
        self.last_stance_s: float | None = None
        self.knee = self.knee_vel = self.ankle = self.ankle_vel = 0.0


@dataclass
class SentJointCommand:
    """One tick's command to both joints, message units (deg, N·m/rad, N·m·s/rad)."""
    t: float
    mode: str
    knee_deg: float
    ankle_deg: float
    knee_k: float
    knee_b: float
    ankle_k: float
    ankle_b: float


class OSLSource(AcquisitionSource):
    def __init__(self, cfg, devices: LegDevices | None = None):
        self.cfg = cfg
        self.devices = devices or LegDevices(cfg)
        self.units = LegUnits.from_config(cfg)
        self.feed = Feed(cfg["osl.offline_feed"]) if cfg["osl.offline"] and cfg["osl.offline_feed"] else None
        self.phase = PhaseDetector(PhaseParams.from_config(cfg), seed=int(cfg["rig.seed"]))
        self.safety = LegSafety(SafetyParams.from_config(cfg))
        self.limiter = CommandLimiter.from_config(cfg)
        self.leg = LegState()
        self.arbiter = CommandArbiter(self.leg, MinJerkPlanner.from_config(cfg), cfg["acquisition.plan_stale_ms"] / 1e3,
                                      self.measured_joints)
        self.rate = {"knee": JointRate(cfg["osl.velocity_cutoff_hz"], DT), "ankle": JointRate(cfg["osl.velocity_cutoff_hz"], DT)}
        self.step_index = 0
        self.t = 0.0
        self.frame = None
        self.last_lab_t = 0.0              # the lab counts as heard at start: homing gives it time to connect
        self.last_estimate_t = 0.0
        self._imu_good = ((0.0, 0.0, 9.81), (0.0, 0.0, 0.0))
        self._force_good = (0.0, 0.0, 0.0)
        self._enc_good = (0.0, 0.0)
        self.home_from: tuple[float, float] | None = None
        self.hold_pose: tuple[float, float] | None = None
        self.safety_events: list[LegSafetyEvent] = []        # drained by the node
        self.sent: deque[SentJointCommand] = deque(maxlen=100_000 if cfg["osl.offline"] else 1000)
        self.counts = {"torque_clamped": 0, "imu_nan": 0, "encoder_nan": 0, "lidar_invalid": 0,
                       "estimate_fallbacks": 0}
        self.command_log = str(cfg["osl.offline_command_log"]) if cfg["osl.offline"] else ""
        self.waiting_for = {x.strip() for x in str(cfg["osl.offline_feed_wait"]).split(",") if x.strip()} \
            if self.feed is not None else set()
        self.wall: list[float] = []
        self._started = False

    # ------------------------------------------------------------ lab inputs (the node calls these)
    def lab_heard(self, service: str = "") -> None:
        self.last_lab_t = self.t
        self.waiting_for.discard(service)

    def on_estimate(self, t: float) -> None:
        self.last_lab_t = self.t
        self.last_estimate_t = self.t

    def on_plan(self, msg) -> str:
        self.last_lab_t = self.t
        return self.arbiter.on_plan(msg)

    def estop(self, source: str) -> None:
        self.safety.request_estop(source)

    def reset(self) -> None:
        self.safety.reset()
        if self.safety.mode == "homing":
            self.home_from = None           # home again from wherever the leg is now

    # ------------------------------------------------------------ AcquisitionSource
    def write_command(self, command: Command) -> None:
        """The arbiter is the command (built here): nothing to take."""

    def measured_joints(self):
        f = self.frame
        return None if f is None else (f.knee_deg, f.knee_vel_dps, f.ankle_deg, f.ankle_vel_dps)

    def start(self) -> None:
        if not self._started:
            self.devices.start()
            self._started = True

    def stop(self) -> None:
        if self._started:
            self._started = False
            self.devices.stop()
            if self.command_log:
                self.write_command_log(self.command_log)

    MODES = ("homing", "walking", "passive", "hold", "estop")

    def write_command_log(self, path: str) -> None:
        """What the SDK actuators received (offline), per joint, next to what this source meant to send."""
        import numpy as np

        out = {"wall_s": np.array(self.wall), "t": np.array([c.t for c in self.sent]),
               "mode": np.array([self.MODES.index(c.mode) for c in self.sent]),
               "knee_deg": np.array([c.knee_deg for c in self.sent]), "ankle_deg": np.array([c.ankle_deg for c in self.sent]),
               "modes": np.array(self.MODES)}
        for j in ("knee", "ankle"):
            sent = self.devices.actuators[j].sent
            out[f"{j}_output_rad"] = np.array([c.args[0] for c in sent if c.method == "set_output_position"])
            out[f"{j}_k"] = np.array([c.kwargs["k"] for c in sent if c.method == "set_output_impedance"])
            out[f"{j}_b"] = np.array([c.kwargs["b"] for c in sent if c.method == "set_output_impedance"])
            out[f"{j}_sdk_mode"] = np.array([c.mode for c in sent if c.method == "set_output_position"])
            out[f"{j}_sign"] = np.array(getattr(self.units, j).sign)
        np.savez_compressed(path, **out)

    def read(self) -> Tick | None:
        if self.waiting_for:
            return Tick(self.t)            # offline: the feed has not started (no tick, no time)
        if self.feed is not None:
            r = self.feed.next()
            if r is None:
                return None
            self.devices.feed(r)
        self.step_index += 1
        t = self.t = self.step_index * DT
        if self.command_log:
            self.wall.append(time.monotonic())
        r = self.devices.read()
        u = self.units
        knee_mot = joint_from_motor_deg(r.knee_motor_rad, u.knee)
        ankle_mot = joint_from_motor_deg(r.ankle_motor_rad, u.ankle)
        kd, ad = u.knee.joint_deg(r.knee_enc_rad), u.ankle.joint_deg(r.ankle_enc_rad)
        enc_ok = math.isfinite(kd) and math.isfinite(ad)
        if enc_ok:
            self._enc_good = (kd, ad)
        else:
            self.counts["encoder_nan"] += 1
            # the frame carries the actuators' own angles (finite) while the joint encoders are not
            kd = kd if math.isfinite(kd) else (knee_mot if math.isfinite(knee_mot) else self._enc_good[0])
            ad = ad if math.isfinite(ad) else (ankle_mot if math.isfinite(ankle_mot) else self._enc_good[1])
        imu_ok = all(math.isfinite(x) for x in (*r.acc, *r.gyro))
        if imu_ok:
            self._imu_good = (tuple(r.acc), tuple(r.gyro))
        else:
            self.counts["imu_nan"] += 1
        force = tuple(r.force) if all(math.isfinite(x) for x in r.force) else self._force_good
        self._force_good = force
        kv, av = self.rate["knee"](kd), self.rate["ankle"](ad)
        rng = r.extra.get("range")
        if rng is None or not rng.valid:
            self.counts["lidar_invalid"] += 1
        r.acc, r.gyro = self._imu_good
        r.force = force
        # the frame in message units, from the same conversion the feed was inverted through
        r.knee_enc_rad, r.ankle_enc_rad = u.knee.encoder_rad(kd), u.ankle.encoder_rad(ad)
        frame = frame_from_readings(t, r, u, rng or NO_RETURN, kv, av, saturated=not imu_ok)
        self.frame = frame
        events = self.phase.step(t, frame.force_n)
        leg = self.leg
        leg.t, leg.phase, leg.swing_index = t, self.phase.phase, self.phase.swing_index
        leg.controller, leg.last_stance_s = self.phase.controller, self.phase.last_stance_s
        leg.knee, leg.knee_vel, leg.ankle, leg.ankle_vel = kd * D2R, kv * D2R, ad * D2R, av * D2R
        for ev in events:
            if ev.kind == "toe_off":
                self.limiter.reset(leg.knee, leg.ankle)
        h = Health(encoders_finite=enc_ok, imu_finite=imu_ok, knee_enc_deg=kd, ankle_enc_deg=ad,
                   knee_motor_deg=knee_mot, ankle_motor_deg=ankle_mot,
                   knee_current_a=r.knee_current_ma / 1e3, ankle_current_a=r.ankle_current_ma / 1e3)
        for tr in self.safety.step(t, leg.phase, h, t - self.last_lab_t, t - self.last_estimate_t):
            if tr.mode in ("passive", "hold", "estop"):
                # the safe pose: the actuators' own angles when a joint encoder cannot be trusted
                self.hold_pose = (kd, ad) if tr.mode != "hold" else (knee_mot, ankle_mot)
            self.safety_events.append(LegSafetyEvent(t=t, state=tr.mode, fault=tr.fault, detail=tr.detail,
                                                     detected_t=tr.detected_t, safe_t=t))
        self._command(t, kd, ad, knee_mot, ankle_mot)
        return Tick(t, [frame], [], [GaitEvent(t=e.t, kind=e.kind, swing=e.swing, controller=e.controller)
                                    for e in events])

    # ------------------------------------------------------------ commands
    def _command(self, t: float, kd: float, ad: float, km: float, am: float) -> None:
        cfg, mode, leg = self.cfg, self.safety.mode, self.leg
        if mode == "homing":
            if self.home_from is None:
                self.home_from = (kd, ad)
                self.devices.home_motor("knee", self.units.knee.sign * kd * D2R)
                self.devices.home_motor("ankle", self.units.ankle.sign * ad * D2R)
                self.limiter.reset(kd * D2R, ad * D2R)
            w = homing_blend(t - (self.safety.t0 if self.safety.t0 is not None else t), cfg["osl.homing_s"])
            k0, b0 = cfg["osl.safe_stiffness_nm_per_rad"], cfg["osl.safe_damping_nms_per_rad"]
            tk, ta = cfg["osl.stance_knee_deg"], cfg["osl.stance_ankle_deg"]
            c = self.limiter.apply_deg(self.home_from[0] + w * (tk - self.home_from[0]), 0.0,
                                       self.home_from[1] + w * (ta - self.home_from[1]), 0.0)
            kk = k0 + w * (cfg["osl.stance_knee_stiffness_nm_per_rad"] - k0)
            ka = k0 + w * (cfg["osl.stance_ankle_stiffness_nm_per_rad"] - k0)
            self._send(t, mode, c.knee, c.ankle, kk, b0, ka, b0, kd, ad)
            return
        if mode in ("passive", "hold", "estop"):
            pk, pa = self.hold_pose if self.hold_pose is not None else (kd, ad)
            c = self.limiter.apply_deg(pk, 0.0, pa, 0.0)
            k, b = cfg["osl.safe_stiffness_nm_per_rad"], cfg["osl.safe_damping_nms_per_rad"]
            self._send(t, mode, c.knee, c.ankle, k, b, k, b, km if mode == "hold" else kd, am if mode == "hold" else ad)
            return
        if leg.phase == "stance":
            c = self.limiter.apply_deg(cfg["osl.stance_knee_deg"], 0.0, cfg["osl.stance_ankle_deg"], 0.0, t)
            self._send(t, mode, c.knee, c.ankle, cfg["osl.stance_knee_stiffness_nm_per_rad"],
                       cfg["osl.knee_damping_nms_per_rad"], cfg["osl.stance_ankle_stiffness_nm_per_rad"],
                       cfg["osl.ankle_damping_nms_per_rad"], kd, ad)
            return
        a = self.arbiter
        if self.safety.no_estimate and a.plan is not None and a.plan_swing == leg.swing_index:
            a.plan = None                  # plans built on a stale pose: the arbiter's own minimum-jerk swing
            self.counts["estimate_fallbacks"] += 1
        cmd = a(self.phase.swing_time(t))
        c = self.limiter.apply(*cmd, t)
        self._send(t, mode, c.knee * R2D, c.ankle * R2D, cfg["osl.knee_stiffness_nm_per_rad"],
                   cfg["osl.knee_damping_nms_per_rad"], cfg["osl.ankle_stiffness_nm_per_rad"],
                   cfg["osl.ankle_damping_nms_per_rad"], kd, ad)

    def _send(self, t, mode, knee_deg, ankle_deg, kk, bk, ka, ba, meas_k, meas_a) -> None:
        cfg = self.cfg
        ck, c1 = torque_clamp(knee_deg * D2R, meas_k * D2R, kk, cfg["osl.knee_torque_limit_nm"])
        ca, c2 = torque_clamp(ankle_deg * D2R, meas_a * D2R, ka, cfg["osl.ankle_torque_limit_nm"])
        if c1 or c2:
            self.counts["torque_clamped"] += 1
        u = self.units
        self.devices.impedance("knee", u.knee.sign * ck, kk, bk)
        self.devices.impedance("ankle", u.ankle.sign * ca, ka, ba)
        self.sent.append(SentJointCommand(t, mode, ck * R2D, ca * R2D, kk, bk, ka, ba))
