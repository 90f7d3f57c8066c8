"""A recorded session as columns: the input of every metric and figure.

:class:`Session` is built from decoded messages (``(rig, topic, msg, log_time_ns)`` as
:func:`services.common.mcap_io.read_messages` yields them) by :meth:`Session.from_messages`, so
the metrics run on a constructed session in the tests exactly as on a recording.  High-rate topics
become numpy columns; event topics stay as lists of Structs.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from schemas import messages as m
from services.common import mcap_io

CONTROLLERS = ("minjerk", "reactive")
_CTRL = {"minjerk": 0, "reactive": 1, "none": -1}
_PHASE = {"stance": 0, "swing": 1}

# topics the analysis reads (the IMU and LIDAR only matter to a re-estimation, which re-reads the file)
ANALYSIS_TOPICS = ("gait/events", "truth/leg", "truth/trips", "sensors/joints", "sensors/load", "estimate/leg",
                   "predict/hip", "plan/trajectory", "plan/bounds")


class _Cols:
    """Rows of floats collected in blocks, then one (N, k) array."""

    def __init__(self, width: int, block: int = 8192):
        self.width = width
        self.block = block
        self._rows: list[tuple] = []
        self._blocks: list[np.ndarray] = []

    def add(self, row: tuple) -> None:
        self._rows.append(row)
        if len(self._rows) >= self.block:
            self._blocks.append(np.asarray(self._rows, dtype=float))
            self._rows = []

    def array(self) -> np.ndarray:
        if self._rows:
            self._blocks.append(np.asarray(self._rows, dtype=float))
            self._rows = []
        if not self._blocks:
            return np.zeros((0, self.width))
        if len(self._blocks) > 1:
            self._blocks = [np.concatenate(self._blocks)]
        return self._blocks[0]


# column layouts
TRUTH_COLS = ["t", "phase", "swing", "controller", "hip_x", "hip_y", "hip_z", "knee_x", "knee_y", "knee_z",
              "ankle_x", "ankle_y", "ankle_z", "heel_x", "heel_y", "heel_z", "toe_x", "toe_y", "toe_z",
              "thigh_deg", "hip_h", "knee_deg", "ankle_deg", "grf_x", "grf_y", "grf_z"]
EST_COLS = ["t", "hip_x", "hip_y", "hip_z", "knee_x", "knee_y", "knee_z", "ankle_x", "ankle_y", "ankle_z",
            "heel_x", "heel_y", "heel_z", "toe_x", "toe_y", "toe_z", "thigh_deg", "hip_h", "lidar_used"]
JOINT_COLS = ["t", "knee_deg", "ankle_deg"]
LOAD_COLS = ["t", "fx", "fy", "fz"]


class Table:
    """Named columns over one (N, k) array, sorted by t."""

    def __init__(self, names: list[str], data: np.ndarray):
        self.names = names
        self.idx = {n: i for i, n in enumerate(names)}
        if len(data) > 1 and np.any(np.diff(data[:, 0]) < 0):
            data = data[np.argsort(data[:, 0], kind="stable")]
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, self.idx[name]]

    def xyz(self, point: str) -> np.ndarray:
        i = self.idx[point + "_x"]
        return self.data[:, i:i + 3]

    def window(self, t0: float, t1: float, *, inclusive: bool = False) -> "Table":
        t = self.data[:, 0]
        a = np.searchsorted(t, t0, side="left")
        b = np.searchsorted(t, t1, side="right" if inclusive else "left")
        return Table.__new_from(self.names, self.idx, self.data[a:b])

    def at(self, t_query: float) -> int | None:
        """Index of the sample nearest to ``t_query`` (None when empty)."""
        t = self.data[:, 0]
        if not len(t):
            return None
        i = int(np.searchsorted(t, t_query))
        if i >= len(t):
            return len(t) - 1
        if i > 0 and abs(t[i - 1] - t_query) <= abs(t[i] - t_query):
            return i - 1
        return i

    @staticmethod
    def __new_from(names, idx, data) -> "Table":
        tb = Table.__new__(Table)
        tb.names, tb.idx, tb.data = names, idx, data
        return tb


@dataclass
class Session:
    """One recording (one rig) of a session."""

    name: str = ""
    rig: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    events: list[m.GaitEvent] = field(default_factory=list)
    trips: list[m.TruthTrip] = field(default_factory=list)
    plans: list[m.PlanTrajectory] = field(default_factory=list)
    bounds: list[m.PlanBounds] = field(default_factory=list)
    predicts: list[m.PredictHip] = field(default_factory=list)
    statuses: list[tuple[str, m.Status]] = field(default_factory=list)   # (service, status)
    truth: Table = field(default_factory=lambda: Table(TRUTH_COLS, np.zeros((0, len(TRUTH_COLS)))))
    estimate: Table = field(default_factory=lambda: Table(EST_COLS, np.zeros((0, len(EST_COLS)))))
    joints: Table = field(default_factory=lambda: Table(JOINT_COLS, np.zeros((0, len(JOINT_COLS)))))
    load: Table = field(default_factory=lambda: Table(LOAD_COLS, np.zeros((0, len(LOAD_COLS)))))
    topics_seen: set[str] = field(default_factory=set)
    undecodable: int = 0
    truncated: bool = False
    path: str | None = None
    keep_bounds: int = 400        # plan/bounds messages kept (Fig. 4 needs one swing)

    @property
    def has_truth(self) -> bool:
        return len(self.truth) > 0

    @property
    def elicitation(self) -> bool | None:
        """Trip elicitation in force during the session, from its metadata (None if unknown)."""
        for rec in ("swingsafe.simulate", "session", "simulation", "config"):
            d = self.metadata.get(rec, {})
            for k in ("trip_elicitation", "trip.enabled", "elicitation"):
                if k in d:
                    return str(d[k]).strip().strip('"').lower() in ("true", "1", "yes", "on")
        return None

    @classmethod
    def from_messages(cls, messages: Iterable[tuple[str, str, Any, int]], *, name: str = "",
                      metadata: dict | None = None, keep_bounds: int = 400) -> "Session":
        s = cls(name=name, metadata=dict(metadata or {}), keep_bounds=keep_bounds)
        tr, es, jo, lo = _Cols(len(TRUTH_COLS)), _Cols(len(EST_COLS)), _Cols(len(JOINT_COLS)), _Cols(len(LOAD_COLS))
        for rig, topic, msg, _lt in messages:
            if not s.rig and rig:
                s.rig = rig
            s.topics_seen.add(topic)
            if topic == "truth/leg":
                tr.add((msg.t, _PHASE.get(msg.phase, 0), msg.swing, _CTRL.get(msg.controller, -1), *msg.hip,
                        *msg.knee, *msg.ankle, *msg.heel, *msg.toe, msg.thigh_angle_deg, msg.hip_height_m,
                        msg.knee_deg, msg.ankle_deg, *msg.grf_n))
            elif topic == "sensors/load":
                lo.add((msg.t, *msg.force_n))
            elif topic == "sensors/joints":
                jo.add((msg.t, msg.knee_deg, msg.ankle_deg))
            elif topic == "estimate/leg":
                es.add((msg.t, *msg.hip, *msg.knee, *msg.ankle, *msg.heel, *msg.toe, msg.thigh_angle_deg,
                        msg.hip_height_m, float(msg.lidar_used)))
            elif topic == "gait/events":
                s.events.append(msg)
            elif topic == "truth/trips":
                s.trips.append(msg)
            elif topic == "plan/trajectory":
                s.plans.append(msg)
            elif topic == "plan/bounds":
                if len(s.bounds) < s.keep_bounds:
                    s.bounds.append(msg)
            elif topic == "predict/hip":
                s.predicts.append(msg)
            elif topic.startswith("status/") and isinstance(msg, m.Status):
                s.statuses.append((topic[len("status/"):], msg))
        s.truth = Table(TRUTH_COLS, tr.array())
        s.estimate = Table(EST_COLS, es.array())
        s.joints = Table(JOINT_COLS, jo.array())
        s.load = Table(LOAD_COLS, lo.array())
        s.events.sort(key=lambda e: e.t)
        s.plans.sort(key=lambda p: p.t)
        return s

    @classmethod
    def load(cls, path: str | Path, *, rig: str | None = None, keep_bounds: int = 400) -> "Session":
        """Read a recording (crash tolerant; bad files raise UserError naming the file)."""
        st = mcap_io.ReadStats()
        msgs = mcap_io.read_messages(path, topics=[*ANALYSIS_TOPICS, "status/*"], stats=st)

        chosen = [rig]

        def filt():  # one rig per session: the one asked for, else the first one in the file
            for rg, topic, msg, lt in msgs:
                if chosen[0] is None and rg:
                    chosen[0] = rg
                if rg == chosen[0]:
                    yield rg, topic, msg, lt

        s = cls.from_messages(filt(), name=Path(path).stem, metadata=mcap_io.read_metadata(path),
                              keep_bounds=keep_bounds)
        s.path = str(path)
        s.undecodable = st.undecodable_total
        s.truncated = bool(st.truncated)
        return s
