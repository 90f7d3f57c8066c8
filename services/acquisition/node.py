"""The acquisition service: the simulated rig (or a recording) on the bus.

Each tick (1 ms of rig time) it advances :class:`RigSimulator` with the swing
command and reads the tick's sensors as one frame; every 10 ms of rig time the
frames and the ground truth go out as ``sensors/batch`` and ``truth/batch``
(``schemas/topics.py``: one message per 10 ms costs the bus a tenth of one per
tick, and the estimator's batch of poses then follows on the same tick).
``gait/events`` and ``truth/trips`` go out as they happen, each event after a
flush of both batches, so that every sample before an event reaches its
consumers first.  The controller of each swing (``rig.controller``; ``ab``
draws it during stance) travels in the ``toe_off`` event, so the planner knows
it.

Commands come from ``plan/trajectory`` for the current swing.  Until the
first plan of a swing arrives, and whenever a plan is missing for longer than
``acquisition.plan_stale_ms`` — for a reactive swing, a plan older than that
— the node drives a safe minimum-jerk swing of its own (the thesis baseline,
re-planned from the measured joint state) and says so: state ``fallback``
with the reason, and the ``fallbacks`` counter.  Every command, whatever its
source, passes the rig's :class:`~services.planning.safety.CommandLimiter`.

With ``acquisition.source = replay`` it publishes the rig topics of a
recording instead (sensors, truth, events, trips), one millisecond of
recorded rig time per tick, in the same messages (a recording made before
frames has its per-sample sensor messages assembled into frames).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from schemas.batching import SENSOR_PARTS, FrameAssembler
from schemas.messages import GaitEvent, PlanTrajectory, SensorBatch, SensorFrame, TruthBatch, TruthLeg, TruthTrip
from services.acquisition.gait_model import GaitModel, GaitParams
from services.acquisition.rig import DT, RigParams, RigSimulator
from services.acquisition.sensors import SensorParams, SensorSuite
from services.acquisition.trip_elicitation import ElicitationParams, TripElicitation
from services.acquisition.user_gait_csv import CsvGait
from services.common.batcher import Batcher
from services.common.errors import UserError
from services.common.leg_model import LegParams, rot_to_quat
from services.common.runtime import Node
from services.planning.minjerk import MinJerkPlanner
from services.planning.safety import CommandLimiter
from services.planning.spline import PiecewiseQuintic

RIG_TOPICS = ("sensors/batch", "truth/batch", "gait/events", "truth/trips")
# what a replay reads: frames, truth samples (the batches' contents) and events; the v1 sensor topics
# of recordings made before frames
REPLAY_TOPICS = ("sensors/frame", "truth/leg", "gait/events", "truth/trips") + SENSOR_PARTS
R2D = 180.0 / math.pi
PLAN_GRID_S = 0.001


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


class _Sampled:
    """A swing trajectory sampled every millisecond from its start (cheap to read at 1 kHz)."""

    def __init__(self, knee: PiecewiseQuintic, ankle: PiecewiseQuintic, t0: float, t1: float):
        self.t0 = t0
        g = np.arange(t0, max(t1, t0 + PLAN_GRID_S) + 0.2, PLAN_GRID_S)
        self.k, self.kv = knee.eval(g), knee.eval(g, 1)
        self.a, self.av = ankle.eval(g), ankle.eval(g, 1)
        self.n = len(g)

    def __call__(self, swing_time: float):
        i = min(max(int(round((swing_time - self.t0) / PLAN_GRID_S)), 0), self.n - 1)
        return float(self.k[i]), float(self.kv[i]), float(self.a[i]), float(self.av[i])


class AcquisitionNode(Node):
    name = "acquisition"
    tick_hz = 1000.0

    def setup(self) -> None:
        self.pubs = {t: self.publisher(t) for t in RIG_TOPICS}
        self.published = {t: 0 for t in RIG_TOPICS}
        self.published["sensors/frame"] = 0          # frames, in their batches
        self.sensor_batch = Batcher(self.pubs["sensors/batch"], lambda t, fs: SensorBatch(t=t, frames=fs))
        self.truth_batch = Batcher(self.pubs["truth/batch"], lambda t, ss: TruthBatch(t=t, samples=ss))
        self.replay = None
        if self.cfg["acquisition.source"] == "replay":
            self._setup_replay()
            return
        self.sim = build_rig(self.cfg)
        seed = int(self.cfg["rig.seed"])
        self.sensors = SensorSuite(self.sim.model, SensorParams.from_config(self.cfg),
                                   rng=np.random.default_rng([seed, 3]))
        self.minjerk = MinJerkPlanner.from_config(self.cfg)
        self.stale_s = self.cfg["acquisition.plan_stale_ms"] / 1e3
        self.subscribe("plan/trajectory", self.on_plan)
        self.plan: _Sampled | None = None
        self.plan_t = -math.inf          # rig time the current plan was made at
        self.plan_swing = -1
        self.fallback: _Sampled | None = None
        self.fallback_swing = -1
        self.n_plans = self.n_fallbacks = self.n_bad_plans = 0
        self.reading = None
        self._swing_start_t = 0.0
        # Plain floats: the live bus's JSON encoder refuses numpy scalars.
        self._q_TI = [float(x) for x in rot_to_quat(self.sim.model.R_TI)]

    def counters(self) -> dict[str, float]:
        self.published["sensors/batch"] = self.sensor_batch.sent
        self.published["truth/batch"] = self.truth_batch.sent
        c = {f"published.{t}": float(n) for t, n in self.published.items()}
        if self.replay is None:
            c.update({"plans": self.n_plans, "fallbacks": self.n_fallbacks, "bad_plans": self.n_bad_plans,
                      **{f"rig.{k}": float(v) for k, v in self.sim.counts.items()},
                      **{f"limiter.{k}": float(v) for k, v in self.sim.limiter.counters().items()}})
        return c

    def on_params(self, changed: dict) -> None:
        if self.replay is not None:
            return
        self.stale_s = self.cfg["acquisition.plan_stale_ms"] / 1e3
        import dataclasses
        self.sim.p = dataclasses.replace(self.sim.p, **{k[4:]: float(v) for k, v in changed.items()
                                                       if k.startswith("rig.") and k[4:] in self.sim.p.__dataclass_fields__})
        if self.sim.elicitation is not None:
            self.sim.elicitation.p = ElicitationParams.from_config(self.cfg)

    def close(self) -> None:
        if self.replay is None:
            self.sim.close()

    # ------------------------------------------------------------ plans
    def on_plan(self, msg: PlanTrajectory) -> None:
        if msg.swing != self.sim.swing_index or self.sim.phase != "swing":
            return
        try:
            knee = PiecewiseQuintic.from_msg(msg.knee)
            ankle = PiecewiseQuintic.from_msg(msg.ankle)
            s = _Sampled(knee, ankle, float(msg.swing_time), float(knee.knots[-1]))
        except (ValueError, TypeError) as e:
            # A malformed plan is dropped; the stale-plan fallback covers the gap.
            self.n_bad_plans += 1
            self.last_error = f"bad plan for swing {msg.swing}: {e}"[:300]
            return
        if not (np.all(np.isfinite(s.k)) and np.all(np.isfinite(s.a))):
            self.n_bad_plans += 1
            return
        self.plan, self.plan_t, self.plan_swing = s, float(msg.t), msg.swing
        self.n_plans += 1

    def _command(self, swing_time: float):
        sim = self.sim
        t = sim.t
        if swing_time == 0.0:
            self._swing_start_t = t
        have = self.plan is not None and self.plan_swing == sim.swing_index
        # A minimum-jerk plan covers the whole swing; a reactive one must keep coming.
        fresh = have and (sim.controller == "minjerk" or t - self.plan_t <= self.stale_s)
        if fresh:
            if self.state == "fallback":
                self.set_state("ok", "")
            return self.plan(swing_time)
        if swing_time <= self.stale_s and not have:
            # The first plan of a swing is normally one message away.
            return self._own_minjerk(swing_time, announce=False)
        return self._own_minjerk(swing_time, announce=True)

    def _own_minjerk(self, swing_time: float, announce: bool):
        sim = self.sim
        if self.fallback is None or self.fallback_swing != sim.swing_index or (announce and self.state != "fallback"):
            r = self.reading
            if r is not None and all(math.isfinite(v) for v in (r.knee_deg, r.knee_vel_dps, r.ankle_deg, r.ankle_vel_dps)):
                ks = (r.knee_deg / R2D, r.knee_vel_dps / R2D)
                as_ = (r.ankle_deg / R2D, r.ankle_vel_dps / R2D)
            else:
                ks, as_ = (sim.knee, sim.knee_vel), (sim.ankle, sim.ankle_vel)
            D = self.minjerk.swing_duration(sim.last_stance_s)
            plan = self.minjerk.replan(swing_time, max(D, swing_time + 0.05), ks, as_)
            self.fallback = _Sampled(plan.knee, plan.ankle, swing_time, plan.duration_s)
            self.fallback_swing = sim.swing_index
            if announce:
                self.n_fallbacks += 1
                age = (sim.t - self.plan_t) * 1e3 if self.plan_swing == sim.swing_index else math.inf
                self.set_state("fallback", f"no fresh plan for swing {sim.swing_index} "
                                           f"({'none' if math.isinf(age) else f'{age:.0f} ms old'}); "
                                           "holding a minimum-jerk swing")
        return self.fallback(swing_time)

    # ------------------------------------------------------------ tick
    def tick(self) -> None:
        if self.replay is not None:
            self._replay_tick()
            return
        sim = self.sim
        sim.step(self._command)
        r = self.reading = self.sensors.sample(sim)
        t = sim.t
        self._frame(SensorFrame(t=t, gyro=r.gyro, accel=r.accel, saturated=r.saturated, range_m=r.range_m,
                                lidar_valid=r.lidar_valid, knee_deg=r.knee_deg, knee_vel_dps=r.knee_vel_dps,
                                ankle_deg=r.ankle_deg, ankle_vel_dps=r.ankle_vel_dps, force_n=r.force_n))
        pts = sim.points
        h = 0.5 * sim.thigh
        qw, qy = math.cos(h), -math.sin(h)     # R_y(−θh)
        a = self._q_TI
        q = [qw * a[0] - qy * a[2], qw * a[1] - qy * a[3], qw * a[2] + qy * a[0], qw * a[3] + qy * a[1]]
        self.truth_batch.add(TruthLeg(
            t=t, phase=sim.phase, swing=sim.swing_index, controller=sim.controller,
            hip=pts["hip"], knee=pts["knee"], ankle=pts["ankle"], heel=pts["heel"], toe=pts["toe"],
            thigh_angle_deg=sim.thigh * R2D, hip_height_m=pts["hip"][2], knee_deg=sim.knee * R2D,
            ankle_deg=sim.ankle * R2D, grf_n=sim.grf, q=q))
        events, trips = sim.drain()
        for e in events:
            self._event(GaitEvent(t=e.t, kind=e.kind, swing=e.swing, controller=e.controller))
        for tr in trips:
            self._trip(TruthTrip(t=tr.t, swing=tr.swing, controller=tr.controller, kind=tr.kind,
                                 point=tr.point, impulse_ns=tr.impulse_ns, position=[float(x) for x in tr.position]))
        self.last_t = t

    # ------------------------------------------------------------ what goes out
    def _frame(self, f: SensorFrame) -> None:
        self.published["sensors/frame"] += 1
        self.sensor_batch.add(f)

    def _event(self, ev: GaitEvent) -> None:
        self.sensor_batch.flush()
        self.truth_batch.flush()
        self.pubs["gait/events"].put(ev)
        self.published["gait/events"] += 1

    def _trip(self, tr: TruthTrip) -> None:
        self.pubs["truth/trips"].put(tr)
        self.published["truth/trips"] += 1

    # ------------------------------------------------------------ replay source
    def _setup_replay(self) -> None:
        from services.common import mcap_io

        path = self.cfg["acquisition.replay_file"]
        if not path or not Path(path).exists():
            raise UserError(f"acquisition.replay_file: {path!r} is not a recording")
        self.replay = iter(mcap_io.read_messages([path], topics=list(REPLAY_TOPICS)))
        self._assembler = FrameAssembler()
        self._frames_seen = False           # frames in the recording: their v1 parts are not needed
        self._pending = None
        self._t_replay = None
        self.sim = None

    def _replay_tick(self) -> None:
        # One millisecond of the recording's rig time per tick, in log order.
        if self._t_replay is None:
            self._pending = next(self.replay, None)
            if self._pending is None:
                self.set_state("degraded", "replay: recording has no rig topics")
                self._t_replay = math.inf
                return
            self._t_replay = float(getattr(self._pending[2], "t", 0.0)) - DT
        self._t_replay += DT
        while self._pending is not None:
            name, msg = self._pending[1], self._pending[2]
            t = float(getattr(msg, "t", 0.0))
            if t > self._t_replay + 1e-9:
                break
            if name in SENSOR_PARTS:
                # a recording made before frames: its four per-sample messages make each frame
                msg = None if self._frames_seen else self._assembler.add(name, msg)
                name = "sensors/frame"
            elif name == "sensors/frame":
                self._frames_seen = True
            if msg is None:
                pass
            elif name == "sensors/frame":
                self._frame(msg)
            elif name == "truth/leg":
                self.truth_batch.add(msg)
            elif name == "gait/events":
                self._event(msg)
            elif name == "truth/trips":
                self._trip(msg)
            self.last_t = max(t, self.last_t) if not math.isnan(self.last_t) else t
            self._pending = next(self.replay, None)
        if self._pending is None and self.state != "done":
            self.sensor_batch.flush()
            self.truth_batch.flush()
            self.set_state("done", "replay finished")
