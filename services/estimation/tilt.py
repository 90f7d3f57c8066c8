"""Gravity in the IMU frame from a long average of the accelerometer, carried along by the gyro (issue 14).

The EKF starts, and restarts after a divergence, from a tilt.  One accelerometer sample is a poor tilt
in walking: at the start of a stance or 200 ms into it (where the EKF re-anchors) the thigh's own
acceleration is 5–15 m/s² in the simulated rig, i.e. 20–40° of tilt error.  With a user gait whose
stance accelerations are a little harsher than the default user's, that error was large enough that
the LIDAR innovations were gated for 300 samples, the filter was declared diverged, re-initialised at
the next stance from another such sample, and so on for every stride (the example CSV: 53
divergences in 53 strides, heel/toe RMSE 79 mm; started from the true tilt, the same recording gives
3.6 mm).

Over a stride the hip's mean acceleration is nearly zero, so the accelerometer's long-run mean, kept in
the *current* IMU frame by rotating the running mean with the gyro, is gravity: a first-order average
with time constant ``tau_s`` (about a stride), rotated each step by the measured rate.  The EKF uses it
in place of the single sample whenever it (re-)initialises once the average has run for ``tau_s``, and
at the session's first stance anchor (200 ms into stance, the foot flat) the EKF compares its tilt with the foot-flat pose,
thigh pitch = knee − ankle (:func:`foot_flat_quat`), and re-initialises from that pose when the two differ
by more than 15° (a start from one bad sample would otherwise be caught only once the LIDAR had been gated
for 300 samples, a stride later).  Measured on an 8 s walk of the example gait: the first swing's
heel/toe RMSE was 333 mm, the others 3 mm.
"""
from __future__ import annotations

import math


def foot_flat_quat(model, knee: float, ankle: float):
    """IMU orientation (w, x, y, z) with the foot flat on level ground: thigh pitch = knee − ankle, no roll or yaw."""
    import numpy as np

    from services.common.leg_model import rot_to_quat, rot_y

    return rot_to_quat(rot_y(-(knee - ankle)) @ model.R_TI)


def pitch_error_deg(model, q, q_ref) -> float:
    """Angle between the thigh axes of two IMU orientations, degrees (0 when ``q_ref`` is None)."""
    if q_ref is None:
        return 0.0
    from services.common.leg_model import quat_to_rot

    R = quat_to_rot(q) @ quat_to_rot(q_ref).T
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


class GravityTracker:
    """Running mean of the specific force in the IMU frame, rotated with the gyro.  Pure, O(1) per step."""

    __slots__ = ("tau", "g", "age", "started")

    def __init__(self, tau_s: float = 1.0):
        self.tau = float(tau_s)
        self.g: list[float] | None = None
        self.age = 0.0
        self.started = False      # the EKF's first stance anchor has been checked against the foot-flat pose

    def update(self, gyro, accel, dt: float) -> None:
        a0, a1, a2 = accel
        if self.g is None:
            self.g = [a0, a1, a2]
            self.age = 0.0
            return
        w0, w1, w2 = gyro
        g0, g1, g2 = self.g
        # the frame rotates by ω dt: a vector fixed in the world is seen rotated by −ω dt (first order)
        c0 = g0 - (w1 * g2 - w2 * g1) * dt
        c1 = g1 - (w2 * g0 - w0 * g2) * dt
        c2 = g2 - (w0 * g1 - w1 * g0) * dt
        k = dt / self.tau if self.tau > 0 else 1.0
        self.g = [c0 + k * (a0 - c0), c1 + k * (a1 - c1), c2 + k * (a2 - c2)]
        self.age += dt

    def ready(self) -> bool:
        return self.g is not None and self.age >= self.tau

    def accel(self) -> list[float] | None:
        """The gravity estimate (as an accelerometer reading, m/s²), or None before ``tau_s`` of data."""
        if not self.ready():
            return None
        n = math.sqrt(sum(x * x for x in self.g))
        return list(self.g) if n > 1e-6 else None

    def angle_deg(self, q) -> float | None:
        """Angle between the tracked gravity and the one the orientation ``q`` (w, x, y, z; IMU → world) implies."""
        g = self.accel()
        if g is None:
            return None
        w, x, y, z = q
        # third row of R(q): the world's z axis in IMU coordinates
        r = (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
        n = math.sqrt(sum(v * v for v in g)) * math.sqrt(sum(v * v for v in r))
        c = sum(a * b for a, b in zip(g, r)) / n if n > 0 else 1.0
        return math.degrees(math.acos(max(-1.0, min(1.0, c))))

    def disagrees(self, q, limit_deg: float = 15.0) -> bool:
        """True once the tracker is ready and ``q``'s gravity is more than ``limit_deg`` from it."""
        a = self.angle_deg(q)
        return a is not None and a > limit_deg

    def reset(self) -> None:
        self.g = None
        self.age = 0.0
