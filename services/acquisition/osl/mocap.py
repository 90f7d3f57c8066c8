"""``swingsafe mocap REC.mcap MARKERS.csv --out OUT.mcap``: motion capture into a leg's recording as truth.

``tune-ekf`` fits the LIDAR pose and the EKF's σ against ``truth/leg`` (the paper did it against
its Vicon, §II-A); on the simulated rig the simulator writes truth, on a real leg it comes from
motion capture.  This command copies a recording and adds, at every sensor frame's time, a
``truth/leg`` sample from a marker file:

``MARKERS.csv``: a header ``t,hip_x,hip_z,knee_x,knee_z,ankle_x,ankle_z,heel_x,heel_z,toe_x,toe_z``,
then one row per capture frame: ``t`` in the recording's rig time (s; synchronise the capture's
clock to the leg's first), positions in metres in the sagittal plane of the world frame, x
forward, z up, the ground at z = 0 (the topic map's truth frame).  Rows in time order, at any rate
(interpolated linearly to the 1 kHz frames; frames outside the capture get none).  The phase of each
sample is the recording's own (``gait/events``: stance from a landing to the next toe-off).
Angles follow the leg model's conventions (services/common/leg_model.py).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from schemas import topics
from schemas.messages import TruthLeg
from services.common.errors import UserError

HELP = "add motion capture to a leg's recording as truth/leg (for tune-ekf)"
POINTS = ("hip", "knee", "ankle", "heel", "toe")
COLUMNS = ("t",) + tuple(f"{p}_{a}" for p in POINTS for a in ("x", "z"))


def add_arguments(p) -> None:
    p.add_argument("recording", metavar="REC.mcap")
    p.add_argument("markers", metavar="MARKERS.csv")
    p.add_argument("--out", required=True, metavar="OUT.mcap")


def read_markers(path) -> np.ndarray:
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise UserError(f"{path}: {e.strerror}") from None
    if not rows or [c.strip() for c in rows[0]] != list(COLUMNS):
        raise UserError(f"{path}: the header must be {','.join(COLUMNS)}")
    try:
        a = np.array([[float(x) for x in r] for r in rows[1:] if r], float)
    except ValueError as e:
        raise UserError(f"{path}: not a number ({e})") from None
    if a.ndim != 2 or len(a) < 2 or a.shape[1] != len(COLUMNS):
        raise UserError(f"{path}: needs at least 2 rows of {len(COLUMNS)} numbers")
    if not np.all(np.isfinite(a)) or not np.all(np.diff(a[:, 0]) > 0):
        raise UserError(f"{path}: every value finite and t strictly increasing")
    return a


def _angle_from_vertical(top, bottom) -> float:
    """Segment angle from straight down, positive with the bottom ahead (flexion-positive thigh)."""
    return math.atan2(bottom[0] - top[0], -(bottom[1] - top[1]))


def truth_at(t: float, m: dict[str, tuple[float, float]], phase: str, swing: int, controller: str) -> TruthLeg:
    th = _angle_from_vertical(m["hip"], m["knee"])
    sh = _angle_from_vertical(m["knee"], m["ankle"])
    phi = math.atan2(m["toe"][1] - m["heel"][1], m["toe"][0] - m["heel"][0])      # foot pitch, toe up positive
    P = {k: [v[0], 0.0, v[1]] for k, v in m.items()}
    return TruthLeg(t=t, phase=phase, swing=swing, controller=controller, hip=P["hip"], knee=P["knee"],
                    ankle=P["ankle"], heel=P["heel"], toe=P["toe"], thigh_angle_deg=math.degrees(th),
                    hip_height_m=m["hip"][1], knee_deg=math.degrees(th - sh), ankle_deg=math.degrees(phi - sh),
                    grf_n=[0.0, 0.0, 0.0])


def run(args, cfg) -> int:
    from services.common import mcap_io
    from services.common.mcap_write import McapWriter

    a = read_markers(args.markers)
    items = list(mcap_io.read_messages([args.recording], samples=False))
    frames_t = [f.t for _r, n, m, _lt in mcap_io.read_messages([args.recording], topics=["sensors/frame"]) for f in [m]]
    if any(n.startswith("truth/") for _r, n, _m, _lt in items):
        raise UserError(f"{args.recording}: already has truth; mocap goes into a recording without it")
    if not frames_t:
        raise UserError(f"{args.recording}: no sensor frames")
    events = sorted(((m.t, m) for _r, n, m, _lt in items if n == "gait/events"), key=lambda x: x[0])
    rig = next((r for r, n, _m, _lt in items if n == "sensors/batch"), cfg["bus.rig"])
    lt_of = {round(m.t, 6): lt for _r, n, m, lt in items if n == "sensors/batch"}
    ft = np.asarray(frames_t)
    inside = (ft >= a[0, 0]) & (ft <= a[-1, 0])
    cols = {c: np.interp(ft[inside], a[:, 0], a[:, i]) for i, c in enumerate(COLUMNS) if c != "t"}
    first = next((ev.kind for _t, ev in events if ev.kind in ("toe_off", "heel_strike", "toe_strike")), "toe_off")
    phase = "stance" if first == "toe_off" else "swing"          # before the first toe-off: stance
    swing, controller, j, n_truth = 0, "none", 0, 0
    recs = [(lt, topics.key(r, n) if r else n, m) for r, n, m, lt in items]
    last_lt = 0
    for k, t in enumerate(ft[inside]):
        while j < len(events) and events[j][0] <= t + 1e-9:
            ev = events[j][1]
            phase = "swing" if ev.kind == "toe_off" else ("stance" if ev.kind in ("heel_strike", "toe_strike") else phase)
            swing, controller = ev.swing, ev.controller
            j += 1
        mk = {p: (float(cols[f"{p}_x"][k]), float(cols[f"{p}_z"][k])) for p in POINTS}
        last_lt = lt_of.get(round(float(t), 6), last_lt)
        recs.append((last_lt, topics.key(rig, "truth/leg"), truth_at(float(t), mk, phase, swing, controller)))
        n_truth += 1
    recs.sort(key=lambda x: x[0])             # one log-time order (stable: a frame's batch before its truth)
    out = Path(args.out)
    with McapWriter(out) as w:
        for lt, key, m in recs:
            w.write(key, m, lt)
    print(f"wrote {out}: {n_truth} truth/leg samples from {len(a)} capture frames "
          f"({(a[-1, 0] - a[0, 0]):.1f} s), {len(ft) - n_truth} frames outside the capture")
    return 0
