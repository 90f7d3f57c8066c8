"""Swings from recordings: thigh angle and hip height against swing time, for train-gp and eval-gp.

A swing runs from a ``toe_off`` gait event to the next ``heel_strike`` or
``toe_strike``.  Its samples are the pose messages strictly inside it: from
``estimate/leg`` when the recording has any (what the service sees live), else
from ``truth/leg`` (the sim's motion capture).  Swing time is rig time minus the
toe-off time.  Each recording is read on its own, because rig time restarts
per session.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

RAD = math.pi / 180.0
SOURCES = ("auto", "estimate", "truth")


@dataclass
class SwingData:
    t_s: np.ndarray          # swing time, s
    thigh_rad: np.ndarray
    height_m: np.ndarray
    swing: int
    controller: str
    source: str              # "estimate" or "truth"
    t_toe_off: float         # rig time, s
    duration_s: float        # toe-off to strike, s
    trip: bool = False       # truth/trips reported a trip in this swing
    recording: str = ""

    def as_tuple(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.t_s, self.thigh_rad, self.height_m


def swings_from_messages(msgs: Iterable[tuple[str, object]], source: str = "auto",
                         min_samples: int = 2, recording: str = "") -> list[SwingData]:
    """``msgs``: (topic name, decoded Struct) in time order (``gait/events``, ``estimate/leg``,
    ``truth/leg``, ``truth/trips``; others are ignored)."""
    if source not in SOURCES:
        raise ValueError(f"pose source {source!r}: expected one of {', '.join(SOURCES)}")
    spans: list[dict] = []
    open_span: dict | None = None
    poses = {"estimate": ([], [], []), "truth": ([], [], [])}
    trips: set[int] = set()
    for topic, m in msgs:
        if topic == "gait/events":
            if m.kind == "toe_off":
                open_span = {"t0": float(m.t), "swing": int(m.swing), "controller": str(m.controller)}
            elif m.kind in ("heel_strike", "toe_strike") and open_span is not None:
                open_span["t1"] = float(m.t)
                spans.append(open_span)
                open_span = None
        elif topic in ("estimate/leg", "truth/leg"):
            t, a, h = float(m.t), float(m.thigh_angle_deg), float(m.hip_height_m)
            if math.isfinite(t) and math.isfinite(a) and math.isfinite(h):
                buf = poses["estimate" if topic == "estimate/leg" else "truth"]
                buf[0].append(t)
                buf[1].append(a * RAD)
                buf[2].append(h)
        elif topic == "truth/trips":
            trips.add(int(m.swing))
    if source == "auto":
        src = "estimate" if poses["estimate"][0] else "truth"
    else:
        src = source
    t_all, a_all, h_all = (np.asarray(v, float) for v in poses[src])
    if t_all.size and np.any(np.diff(t_all) < 0):
        order = np.argsort(t_all, kind="stable")
        t_all, a_all, h_all = t_all[order], a_all[order], h_all[order]
    out = []
    for sp in spans:
        lo = np.searchsorted(t_all, sp["t0"], side="right")
        hi = np.searchsorted(t_all, sp["t1"], side="left")
        if hi - lo < max(min_samples, 2):
            continue
        t = t_all[lo:hi] - sp["t0"]
        keep = np.concatenate([[True], np.diff(t) > 0])   # duplicate time stamps: keep the first
        out.append(SwingData(t[keep], a_all[lo:hi][keep], h_all[lo:hi][keep], sp["swing"], sp["controller"],
                             src, sp["t0"], sp["t1"] - sp["t0"], sp["swing"] in trips, recording))
    return out


TOPICS = ("gait/events", "estimate/leg", "truth/leg", "truth/trips")


def load_swings(paths: Iterable[str | Path], source: str = "auto", min_samples: int = 2) -> list[SwingData]:
    """Swings of every recording (missing or non-MCAP files raise UserError from mcap_io)."""
    from services.common.mcap_io import read_messages

    out: list[SwingData] = []
    for p in paths:
        msgs = ((topic, msg) for _rig, topic, msg, _lt in read_messages([p], topics=TOPICS))
        out.extend(swings_from_messages(msgs, source, min_samples, recording=str(p)))
    return out


def training_swings(swings: list[SwingData]) -> tuple[list[SwingData], int]:
    """The swings a hip predictor may learn from: without a trip (issue 14).

    A tripped swing ends early, at a toe strike or a catch, with the hip still coming down: its thigh
    angle and hip height are not the user's swing, and a GP trained on them forecasts trips as normal
    walking.  Returns (kept swings, number excluded); refuses (UserError) when fewer than 2 remain.
    """
    from services.common.errors import UserError

    kept = [s for s in swings if not s.trip]
    n_out = len(swings) - len(kept)
    if n_out and len(kept) < 2:
        raise UserError(f"{n_out} of {len(swings)} training swings tripped and are not used to train the hip "
                        "predictor; fewer than 2 remain (is the gait walkable? `swingsafe gait check CSV`)")
    return kept, n_out
