"""The 3-D scene: ground, estimated leg, truth ghost, LIDAR beam, heel/toe traces, trip markers.

Drawn in the estimator's step frame (toe of the last stance at x = y = 0, ground z = 0); truth is
re-expressed in the step frame of the same stance (:meth:`LabView.truth_in_step_frame`).  All
points come from the messages; the LIDAR origin and beam come from the one leg model
(:class:`services.common.leg_model.LegModel`) applied to the estimated IMU pose.
"""
from __future__ import annotations

import numpy as np

from services.common.leg_model import LegModel
from web.state import H_HEEL, H_T, H_TOE, LabView

SEG = (("hip", "knee"), ("knee", "ankle"), ("ankle", "heel"), ("ankle", "toe"), ("heel", "toe"))
MARKS = ("hip", "knee", "ankle", "heel", "toe")
MARK_COLORS = np.array([[31, 119, 180], [44, 160, 44], [255, 127, 14], [227, 168, 0], [142, 68, 173]], np.uint8)
LEG = (30, 60, 200)
GHOST = (240, 205, 70)       # truth: the paper's motion-capture yellow
BEAM_ON = (0, 200, 80)
BEAM_OFF = (200, 200, 200)
TRACE_PTS = 150
MAX_TRIP_MARKERS = 20


def leg_segments(pts: dict) -> np.ndarray:
    """(5, 2, 3) thigh, shank and foot segments from hip/knee/ankle/heel/toe points."""
    return np.array([[pts[a], pts[b]] for a, b in SEG], dtype=np.float32)


def polyline(p: np.ndarray, max_pts: int = TRACE_PTS) -> np.ndarray:
    """(N, 3) points → (M, 2, 3) consecutive segments, subsampled to at most ``max_pts`` points."""
    if p.shape[0] > max_pts:
        idx = np.unique(np.linspace(0, p.shape[0] - 1, max_pts).round().astype(int))
        p = p[idx]
    if p.shape[0] < 2:
        return np.zeros((1, 2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)


class LegScene:
    def __init__(self, scene, model: LegModel):
        self.scene = scene
        self.model = model
        scene.set_up_direction("+z")
        # no shadow passes: they add nothing a clinician needs and dominate software-rendered frames
        scene.configure_default_lights(enabled=True, cast_shadow=False)
        self.ground = scene.add_grid("/ground", width=4.0, height=2.0, plane="xy", cell_size=0.1,
                                     section_size=0.5, position=(0.3, 0.0, 0.0), shadow_opacity=0.0)
        z = np.zeros((len(SEG), 2, 3), np.float32)
        self.leg = scene.add_line_segments("/estimate/leg", z, LEG, thickness=6.0, thickness_units="screen")
        self.marks = scene.add_point_cloud("/estimate/points", np.zeros((5, 3), np.float32), MARK_COLORS,
                                           point_size=0.05, point_shape="circle", precision="float32")
        self.ghost = scene.add_line_segments("/truth/leg", z, GHOST, thickness=3.0, thickness_units="screen",
                                             visible=False)
        self.beam = scene.add_line_segments("/estimate/lidar_beam", np.zeros((1, 2, 3), np.float32), BEAM_ON,
                                            thickness=2.5, thickness_units="screen")
        zz = np.zeros((1, 2, 3), np.float32)
        self.trace = {(sw, pt): scene.add_line_segments(f"/traces/{sw}_{pt}", zz, c, thickness=th,
                                                        thickness_units="screen")
                      for sw, th in (("current", 2.5), ("last", 1.2))
                      for pt, c in (("heel", (230, 110, 20)), ("toe", (142, 68, 173)))}
        self.trip_marks: list = []
        self.trip_label = None
        self._drawn_trips = 0
        self._version = -1
        self._trace_len = {"current": -1, "last": -1}
        self._beam_on = True
        self.updates = 0

    def update(self, view: LabView) -> bool:
        if view.version == self._version:
            return False
        e = view.estimate
        if e is not None:
            pts = {k: getattr(e, k) for k in MARKS}
            self.leg.points = leg_segments(pts)
            self.marks.points = np.asarray([pts[k] for k in MARKS], np.float32)
            w = self.model.forward_from_imu(np.asarray(e.q), np.asarray(e.p), np.radians(e.knee_deg),
                                            np.radians(e.ankle_deg))
            lid0, d = np.asarray(w["lidar"]), np.asarray(w["beam"])
            ell = float(np.minimum(self.model.lidar_length_world(lid0, d), 3.0))
            self.beam.points = np.array([[lid0, lid0 + ell * d]], np.float32)
            if e.lidar_used != self._beam_on:
                self._beam_on = e.lidar_used
                self.beam.colors = np.array([[BEAM_ON if e.lidar_used else BEAM_OFF] * 2], np.uint8)
        t = view.truth
        if t is not None:
            pts = {k: view.truth_in_step_frame(getattr(t, k)) for k in MARKS}
            self.ghost.points = leg_segments(pts)
            if not self.ghost.visible:
                self.ghost.visible = True
        for which, sw in (("current", view.current), ("last", view.last)):
            n = len(sw.rows) if sw is not None else 0
            key = (id(sw), n)
            if key == self._trace_len[which]:
                continue
            self._trace_len[which] = key
            a = sw.array() if sw is not None else np.zeros((0, 11))
            self.trace[(which, "heel")].points = polyline(a[:, H_HEEL])
            self.trace[(which, "toe")].points = polyline(a[:, H_TOE])
        self._draw_trips(view)
        self._version = view.version       # only once drawn (a failure mid-way is retried next tick)
        self.updates += 1
        return True

    def _draw_trips(self, view: LabView) -> None:
        trips = list(view.trips)
        total = sum(view.trips_by_controller.values())
        if total == self._drawn_trips:
            return
        new = trips[-min(total - self._drawn_trips, len(trips)):] if trips else []
        self._drawn_trips = total
        for m, pos in new:
            k = len(self.trip_marks)
            s = self.scene.add_icosphere(f"/trips/{total}_{k}", radius=0.025, color=(230, 20, 20), subdivisions=2,
                                         cast_shadow=False, receive_shadow=False,
                                         position=tuple(float(x) for x in pos))
            self.trip_marks.append(s)
        if self.trip_label is None and new:
            self.trip_label = self.scene.add_label("/trips/last", "", position=(0.0, 0.0, 0.0))
        if new:
            m, pos = new[-1]
            self.trip_label.text = f"trip: {m.kind} ({m.point}) t={m.t:.2f} s, {m.controller}"
            self.trip_label.position = tuple(float(x) for x in pos + np.array([0.0, 0.0, 0.06]))
        while len(self.trip_marks) > MAX_TRIP_MARKERS:
            self.trip_marks.pop(0).remove()
