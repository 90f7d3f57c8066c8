"""Where the prosthesis's data comes from: the acquisition-source interface and its two implementations.

In the manner of opensourceleg's hardware interfaces: a small ABC that a device driver (or a
simulator, or a recording) implements, usable as a context manager.  Each call of
:meth:`AcquisitionSource.read` is one tick of the controller (1 ms): it applies the command in
force, samples every sensor together and returns the :class:`Tick`.  A real Open Source Leg
adapter implements the same three methods in its own process; nothing else in the service
changes.

* :class:`SimulatedRig`: the pybullet rig (:class:`~services.acquisition.rig.RigSimulator`) with
  its sensor suite, and ground truth;
* :class:`RecordingReplay`: a recording, one millisecond of its rig time per tick (no commands).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from schemas.batching import SENSOR_PARTS, FrameAssembler
from schemas.messages import GaitEvent, SensorFrame, TruthLeg, TruthTrip
from schemas.resolution import quantise_msg, res
from services.acquisition.source_base import AcquisitionSource, Command, Tick  # noqa: F401 (API)
from services.acquisition.gait_model import GaitModel, GaitParams
from services.acquisition.rig import DT, RigParams, RigSimulator
from services.acquisition.sensors import SensorParams, SensorSuite
from services.acquisition.trip_elicitation import ElicitationParams, TripElicitation
from services.acquisition.user_gait_csv import CsvGait
from services.common.errors import UserError
from services.common.leg_model import LegParams, rot_to_quat
from services.common.safety import CommandLimiter

R2D = 180.0 / math.pi
_P_TRUTH, _A_TRUTH, _F_TRUTH, _Q_TRUTH = (10 ** res(k).decimals for k in ("truth_position", "truth_angle",
                                                                          "truth_force", "truth_quat"))


def build_rig(cfg) -> RigSimulator:
    """The rig a configuration describes (also used by tests and the bench)."""
    seed = int(cfg["rig.seed"])
    csv = cfg["gait.user_gait_csv"]
    if csv:
        source = CsvGait(csv)
    else:
        source = GaitModel(GaitParams.from_config(cfg), rng=np.random.default_rng([seed, 1]))
    elic = None
    if cfg["trip.enabled"]:
        elic = TripElicitation(ElicitationParams.from_config(cfg), rng=np.random.default_rng([seed, 2]))
    return RigSimulator(source, RigParams.from_config(cfg), leg=LegParams.from_config(cfg),
                        elicitation=elic, seed=seed, limiter=CommandLimiter.from_config(cfg))


class SimulatedRig(AcquisitionSource):
    """The simulated prosthesis and user: frames from the sensor suite, truth from the simulator."""

    def __init__(self, cfg):
        self.sim = build_rig(cfg)
        self.sensors = SensorSuite(self.sim.model, SensorParams.from_config(cfg),
                                   rng=np.random.default_rng([int(cfg["rig.seed"]), 3]))
        self.command: Command | None = None
        self.frame: SensorFrame | None = None       # the newest
        # plain floats: the live bus's JSON encoder refuses numpy scalars
        self._q_TI = [float(x) for x in rot_to_quat(self.sim.model.R_TI)]

    def write_command(self, command: Command) -> None:
        self.command = command

    def measured_joints(self) -> tuple | None:
        """The newest encoder reading, deg and deg/s (knee, knee rate, ankle, ankle rate)."""
        f = self.frame
        return None if f is None else (f.knee_deg, f.knee_vel_dps, f.ankle_deg, f.ankle_vel_dps)

    def read(self) -> Tick:
        sim = self.sim
        sim.step(self.command)
        r = self.sensors.sample(sim)
        t = sim.t
        self.frame = SensorFrame(t=t, gyro=r.gyro, accel=r.accel, saturated=r.saturated, range_m=r.range_m,
                                 lidar_valid=r.lidar_valid, knee_deg=r.knee_deg, knee_vel_dps=r.knee_vel_dps,
                                 ankle_deg=r.ankle_deg, ankle_vel_dps=r.ankle_vel_dps, force_n=r.force_n)
        pts = sim.points
        h = 0.5 * sim.thigh
        qw, qy = math.cos(h), -math.sin(h)     # R_y(−θh): the thigh's pitch on the IMU's mounting
        a = self._q_TI
        q = [qw * a[0] - qy * a[2], qw * a[1] - qy * a[3], qw * a[2] + qy * a[0], qw * a[3] + qy * a[1]]
        # truth at motion-capture precision (schemas/resolution.py: 0.1 mm, 0.01°, 0.1 N), rounded
        # here as round(x · 10^d) / 10^d (resolution.rnd, inlined: 26 values a millisecond)
        P, A, F, Q = _P_TRUTH, _A_TRUTH, _F_TRUTH, _Q_TRUTH
        hip, kn, an, he, to, grf = pts["hip"], pts["knee"], pts["ankle"], pts["heel"], pts["toe"], sim.grf
        truth = TruthLeg(t=t, phase=sim.phase, swing=sim.swing_index, controller=sim.controller,
                         hip=[round(hip[0] * P) / P, round(hip[1] * P) / P, round(hip[2] * P) / P],
                         knee=[round(kn[0] * P) / P, round(kn[1] * P) / P, round(kn[2] * P) / P],
                         ankle=[round(an[0] * P) / P, round(an[1] * P) / P, round(an[2] * P) / P],
                         heel=[round(he[0] * P) / P, round(he[1] * P) / P, round(he[2] * P) / P],
                         toe=[round(to[0] * P) / P, round(to[1] * P) / P, round(to[2] * P) / P],
                         thigh_angle_deg=round(sim.thigh * R2D * A) / A, hip_height_m=round(hip[2] * P) / P,
                         knee_deg=round(sim.knee * R2D * A) / A, ankle_deg=round(sim.ankle * R2D * A) / A,
                         grf_n=[round(float(grf[0]) * F) / F, round(float(grf[1]) * F) / F, round(float(grf[2]) * F) / F],
                         q=[round(q[0] * Q) / Q, round(q[1] * Q) / Q, round(q[2] * Q) / Q, round(q[3] * Q) / Q])
        events, trips = sim.drain()
        return Tick(t, [self.frame], [truth],
                    [quantise_msg(GaitEvent(t=e.t, kind=e.kind, swing=e.swing, controller=e.controller)) for e in events],
                    [quantise_msg(TruthTrip(t=tr.t, swing=tr.swing, controller=tr.controller, kind=tr.kind,
                                            point=tr.point, impulse_ns=float(tr.impulse_ns),
                                            position=[float(x) for x in tr.position])) for tr in trips])

    def stop(self) -> None:
        self.sim.close()


# what a replay reads: frames and truth samples (the batches' contents), events and trips; the v1
# sensor topics of recordings made before frames
REPLAY_TOPICS = ("sensors/frame", "truth/leg", "gait/events", "truth/trips") + SENSOR_PARTS


class RecordingReplay(AcquisitionSource):
    """A recording's rig topics, one millisecond of its rig time per tick, in log order."""

    def __init__(self, path: str):
        from services.common import mcap_io

        if not path or not Path(path).exists():
            raise UserError(f"acquisition.replay_file: {path!r} is not a recording")
        self.items = iter(mcap_io.read_messages([path], topics=list(REPLAY_TOPICS)))
        self.assembler = FrameAssembler()
        self.frames_seen = False           # frames in the recording: their v1 parts are not needed
        self.pending = next(self.items, None)
        self.t = float(getattr(self.pending[2], "t", 0.0)) - DT if self.pending is not None else math.inf

    def read(self) -> Tick | None:
        if self.pending is None:
            return None
        self.t += DT
        tick = Tick(self.t)
        while self.pending is not None:
            name, msg = self.pending[1], self.pending[2]
            if float(getattr(msg, "t", 0.0)) > self.t + 1e-9:
                break
            if name in SENSOR_PARTS:
                # a recording made before frames: its four per-sample messages make each frame
                msg = None if self.frames_seen else self.assembler.add(name, msg)
                name = "sensors/frame"
            elif name == "sensors/frame":
                self.frames_seen = True
            if msg is not None:
                if name == "sensors/frame":
                    tick.frames.append(msg)
                elif name == "truth/leg":
                    tick.truths.append(msg)
                elif name == "gait/events":
                    tick.events.append(msg)
                elif name == "truth/trips":
                    tick.trips.append(msg)
            self.pending = next(self.items, None)
        return tick
