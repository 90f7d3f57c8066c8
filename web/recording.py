"""Recording control (start/stop with session name and notes) and replay scrubbing.

Control protocol (spoken by ``services/recorder/node.py``):

* ``swingsafe/{rig}/recorder/control`` — a signed :class:`schemas.messages.ParamSet` with
  ``key = "recorder.control"`` and ``value = {"cmd": "start"|"stop", "session": str, "notes": str}``,
  signed with the lab secret like every parameter change (clinician only, checked on the server);
  the recorder verifies it with :class:`services.common.auth.RequestVerifier`.
* ``swingsafe/{rig}/recorder/state`` — JSON :class:`RecorderState`, on every change and at 1 Hz.

Replay: :class:`Replay` loads an MCAP with :func:`services.common.mcap_io.read_messages` and
rebuilds a :class:`web.state.LabView` at any time of the recording (the scrub slider).
"""
from __future__ import annotations

import bisect
import math
from pathlib import Path

import msgspec

from schemas import topics
from schemas.messages import EstimateLeg, GaitEvent, PlanBounds, PlanTrajectory, PredictHip, TruthLeg, TruthTrip
from services.common import auth as lab_auth
from services.common.errors import UserError
from services.common.mcap_io import read_messages
from web.state import LabView

CONTROL_KEY = "recorder.control"


class RecorderState(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    recording: bool = False
    session: str = ""
    notes: str = ""
    path: str = ""
    messages: int = 0
    bytes: int = 0
    started_wall: float = 0.0
    error: str = ""
    last_request: str = ""
    last_ok: bool = True
    last_reason: str = ""
    wall_time: float = 0.0
    free_gb: float = -1.0
    warning: str = ""


def control_key(rig: str) -> str:
    return topics.key(rig, "recorder/control")


def state_key(rig: str) -> str:
    return topics.key(rig, "recorder/state")


def make_control(cmd: str, session: str, notes: str, secret: bytes, client: str):
    return lab_auth.make_request(CONTROL_KEY, {"cmd": cmd, "session": session, "notes": notes}, secret,
                                 session=client)


def safe_session_name(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_" else "_" for c in name.strip())[:60]
    return keep or "session"


# ---------------------------------------------------------------------- replay

REPLAY_TOPICS = ["estimate/leg", "truth/leg", "gait/events", "truth/trips", "predict/hip", "plan/trajectory",
                 "plan/bounds"]


class Replay:
    """One recording, held decimated in memory, that can be viewed at any rig time."""

    def __init__(self, path: str | Path, rig: str | None = None, pose_hz: float = 200.0):
        self.path = Path(path)
        self.items: list[tuple[float, str, object]] = []
        period = 1.0 / pose_hz
        last_pose: dict[str, float] = {}
        rigs: set[str] = set()
        for r, name, msg, _ in read_messages(self.path, topics=REPLAY_TOPICS):
            if rig is not None and r != rig:
                continue
            rigs.add(r)
            t = getattr(msg, "t", None)
            if not isinstance(t, float) or not math.isfinite(t):
                continue
            if name in ("estimate/leg", "truth/leg"):
                if t - last_pose.get(name, -math.inf) < period:
                    continue
                last_pose[name] = t
            self.items.append((t, name, msg))
        if not self.items:
            raise UserError(f"{self.path}: no estimate, truth, plan or forecast messages to replay")
        self.rig = sorted(rigs)[0]
        self.items.sort(key=lambda x: x[0])
        self.times = [x[0] for x in self.items]
        self.toe_offs = [x[0] for x in self.items if x[1] == "gait/events" and x[2].kind == "toe_off"]
        if not self.toe_offs:     # no events: swings from the estimator's phase
            prev = "stance"
            for t, name, m in self.items:
                if name == "estimate/leg":
                    if m.phase == "swing" and prev != "swing":
                        self.toe_offs.append(t)
                    prev = m.phase
        self.t0, self.t1 = self.times[0], self.times[-1]

    def view_at(self, t: float) -> LabView:
        """The dashboard's view at rig time t: the swing in progress and the one before it."""
        k = bisect.bisect_right(self.toe_offs, t)
        start = self.toe_offs[k - 2] - 0.3 if k >= 2 else self.t0
        i0 = bisect.bisect_left(self.times, start)
        i1 = bisect.bisect_right(self.times, t)
        v = LabView(self.rig)
        for tt, name, m in self.items[i0:i1]:
            feed(v, name, m)
        # counters over the whole recording up to t, for the status text
        v.swing_count = bisect.bisect_right(self.toe_offs, t)
        return v


def feed(v: LabView, name: str, m, wall: float = math.nan, keep: bool = True) -> None:
    if name == "estimate/leg":
        v.on_estimate(m, wall, keep)
    elif name == "truth/leg":
        v.on_truth(m)
    elif name == "gait/events":
        v.on_event(m)
    elif name == "truth/trips":
        v.on_trip(m)
    elif name == "predict/hip":
        v.on_predict(m)
    elif name == "plan/trajectory":
        v.on_trajectory(m)
    elif name == "plan/bounds":
        v.on_bounds(m)


TYPES = {"estimate/leg": EstimateLeg, "truth/leg": TruthLeg, "gait/events": GaitEvent, "truth/trips": TruthTrip,
         "predict/hip": PredictHip, "plan/trajectory": PlanTrajectory, "plan/bounds": PlanBounds}
