"""The acquisition service: an acquisition source (the simulated rig, or a recording) on the bus.

Each tick (1 ms of rig time) reads the source (:mod:`services.acquisition.source`): the rig
follows the command in force and its sensors are sampled together as one frame.  Every 10 ms of
rig time the frames and the ground truth go out as ``sensors/batch`` and ``truth/batch``
(``schemas/topics.py``: one message per 10 ms costs the bus a tenth of one per tick, and the
estimator's batch of poses then follows on the same tick).  ``gait/events`` and ``truth/trips``
go out as they happen, each event after a flush of both batches, so that every sample before an
event reaches its consumers first.  The controller of each swing (``rig.controller``; ``ab``
draws it during stance) travels in the ``toe_off`` event, so the planner knows it.

The command is the :class:`~services.acquisition.arbiter.CommandArbiter`'s: the newest
``plan/trajectory`` of the swing, or its own minimum-jerk fallback when that is missing or stale
(state ``fallback``, with the reason).  Every command, whatever its source, passes the rig's
command limiter.  With ``acquisition.source = replay`` a recording's rig topics go out instead,
in the same messages (nothing is commanded).

With ``acquisition.source = osl`` the source is an Open Source Leg
(:class:`~services.acquisition.osl.source.OSLSource`, its own arbiter and safety): it hears the
lab (``estimate/batch``, ``plan/trajectory``, the lab services' heartbeats) for its watchdog,
takes ``osl.estop`` from the dashboard and SIGUSR1 from the leg's own computer as an emergency
stop, and publishes each safety mode change on ``safety/leg``.  Only this branch imports the
SDK, and the simulator is imported only for ``sim`` and ``replay``: the leg's environment has
no pybullet.
"""
from __future__ import annotations

import dataclasses
import signal
import threading

from schemas.messages import PlanTrajectory, SensorBatch, TruthBatch
from services.acquisition.arbiter import CommandArbiter
from services.acquisition.source_base import Tick
from services.acquisition.trip_elicitation import ElicitationParams
from services.common.batcher import Batcher
from services.common.runtime import Node
from services.planning.minjerk import MinJerkPlanner

RIG_TOPICS = ("sensors/batch", "truth/batch", "gait/events", "truth/trips")
LAB_HEARTBEATS = ("estimation", "prediction", "planning", "recorder", "dashboard")


def __getattr__(name: str):
    # the simulator's names, imported when asked for (the leg's environment has no pybullet)
    if name in ("build_rig", "SimulatedRig", "RecordingReplay"):
        from services.acquisition import source

        return getattr(source, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class AcquisitionNode(Node):
    name = "acquisition"
    tick_hz = 1000.0

    def setup(self) -> None:
        self.pubs = {t: self.publisher(t) for t in RIG_TOPICS}
        self.published = {t: 0 for t in RIG_TOPICS}
        self.published["sensors/frame"] = 0          # frames, in their batches
        self.sensor_batch = Batcher(self.pubs["sensors/batch"], lambda t, fs: SensorBatch(t=t, frames=fs))
        self.truth_batch = Batcher(self.pubs["truth/batch"], lambda t, ss: TruthBatch(t=t, samples=ss))
        self.arbiter = None
        self.osl = None
        kind = self.cfg["acquisition.source"]
        if kind == "osl":
            self._setup_osl()
        elif kind == "replay":
            from services.acquisition.source import RecordingReplay

            self.source = RecordingReplay(self.cfg["acquisition.replay_file"])
        else:
            from services.acquisition.source import SimulatedRig

            self.source = SimulatedRig(self.cfg)
            self.arbiter = CommandArbiter(self.source.sim, MinJerkPlanner.from_config(self.cfg),
                                          self.cfg["acquisition.plan_stale_ms"] / 1e3, self.source.measured_joints)
            self.source.write_command(self.arbiter)
            self.subscribe("plan/trajectory", self.on_plan)
        self.source.start()

    def _setup_osl(self) -> None:
        from services.acquisition.osl.source import OSLSource

        self.source = self.osl = OSLSource(self.cfg)
        self.arbiter = self.osl.arbiter
        self.pubs["safety/leg"] = self.publisher("safety/leg")
        self.published["safety/leg"] = 0
        self.subscribe("plan/trajectory", self.on_plan)
        self.subscribe("estimate/batch", lambda m: self.osl.on_estimate(m.t))
        for s in LAB_HEARTBEATS:
            self.subscribe(f"status/{s}", lambda _m, s=s: self.osl.lab_heard(s))
        if self.cfg["osl.estop"]:
            self.osl.estop("dashboard: osl.estop")
        if threading.current_thread() is threading.main_thread():
            # the leg's own emergency stop: `systemctl kill -s USR1 swingsafe-leg` or a button's script
            signal.signal(signal.SIGUSR1, lambda *_: self.osl.estop("leg computer: SIGUSR1"))

    # the simulator, its arbiter's counts (tests, simulate and the bench read them)
    sim = property(lambda self: getattr(self.source, "sim", None))
    n_plans = property(lambda self: self.arbiter.n_plans)
    n_fallbacks = property(lambda self: self.arbiter.n_fallbacks)
    stale_s = property(lambda self: self.arbiter.stale_s)

    def counters(self) -> dict[str, float]:
        self.published["sensors/batch"] = self.sensor_batch.sent
        self.published["truth/batch"] = self.truth_batch.sent
        c = {f"published.{t}": float(n) for t, n in self.published.items()}
        if self.osl is not None:
            o, a = self.osl, self.arbiter
            c.update({"plans": a.n_plans, "fallbacks": a.n_fallbacks, "bad_plans": a.n_bad_plans,
                      **{f"osl.{k}": float(v) for k, v in o.counts.items()},
                      **{f"safety.{k}": float(v) for k, v in o.safety.counts.items()},
                      **{f"limiter.{k}": float(v) for k, v in o.limiter.counters().items()}})
            return c
        if self.arbiter is not None:
            a = self.arbiter
            c.update({"plans": a.n_plans, "fallbacks": a.n_fallbacks, "bad_plans": a.n_bad_plans,
                      **{f"rig.{k}": float(v) for k, v in self.sim.counts.items()},
                      **{f"limiter.{k}": float(v) for k, v in self.sim.limiter.counters().items()}})
        return c

    def on_params(self, changed: dict) -> None:
        if self.osl is not None:
            self.arbiter.stale_s = self.cfg["acquisition.plan_stale_ms"] / 1e3
            if "osl.estop" in changed:
                if changed["osl.estop"]:
                    self.osl.estop("dashboard: osl.estop")
                else:
                    self.osl.reset()
            return
        if self.arbiter is None:
            return
        self.arbiter.stale_s = self.cfg["acquisition.plan_stale_ms"] / 1e3
        sim = self.sim
        sim.p = dataclasses.replace(sim.p, **{k[4:]: float(v) for k, v in changed.items()
                                             if k.startswith("rig.") and k[4:] in sim.p.__dataclass_fields__})
        if sim.elicitation is not None:
            sim.elicitation.p = ElicitationParams.from_config(self.cfg)

    def close(self) -> None:
        self.source.stop()

    def on_plan(self, msg: PlanTrajectory) -> None:
        why = self.osl.on_plan(msg) if self.osl is not None else self.arbiter.on_plan(msg)
        if why:
            self.last_error = why

    def tick(self) -> None:
        tick = self.source.read()
        if tick is None:
            if self.state != "done":
                self.sensor_batch.flush()
                self.truth_batch.flush()
                self.set_state("done", "replay finished")
            return
        self._publish(tick)
        if self.osl is not None:
            self._osl_state()
            return
        a = self.arbiter
        if a is not None and (a.state, a.why) != (self.state, self.state_why):
            self.set_state(a.state, a.why)

    def _osl_state(self) -> None:
        o = self.osl
        for ev in o.safety_events:
            self.pubs["safety/leg"].put(ev)
            self.published["safety/leg"] += 1
        o.safety_events.clear()
        mode, a = o.safety.mode, self.arbiter
        if o.waiting_for:
            state, why = "degraded", f"offline feed waiting for {', '.join(sorted(o.waiting_for))}"
        elif mode in ("passive", "hold", "estop"):
            state, why = "fallback", f"{mode}: {o.safety.fault}"
        elif mode == "homing":
            state, why = "degraded", "homing"
        else:
            state, why = a.state, a.why
        if (state, why) != (self.state, self.state_why):
            self.set_state(state, why)

    def _publish(self, tick: Tick) -> None:
        for f in tick.frames:
            self.published["sensors/frame"] += 1
            self.sensor_batch.add(f)
        for s in tick.truths:
            self.truth_batch.add(s)
        for ev in tick.events:
            self.sensor_batch.flush()
            self.truth_batch.flush()
            self.pubs["gait/events"].put(ev)
            self.published["gait/events"] += 1
        for tr in tick.trips:
            self.pubs["truth/trips"].put(tr)
            self.published["truth/trips"] += 1
        if tick.frames or tick.truths or tick.events:
            self.last_t = tick.t
