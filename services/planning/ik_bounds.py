"""Closed-form IK ground-contact bounds (paper eqs. 27–28).

For a predicted thigh angle θh and hip height z_h at each sample time, and the
other joint's planned angle there, find the angles of the planned joint at
which the toe (eq. 27) or the heel (eq. 28) touches the ground z = 0.

The planar kinematics are those of :class:`services.common.leg_model.LegModel`
(see :meth:`LegModel.planar` and services/README.md): with shank angle
s = θh − θk and foot pitch φ = s + θa, a foot point at (f forward, −a_h down)
of the ankle has height

    z = z_h − L_t cos θh − L_s cos s + f sin φ − a_h cos φ,

f = toe_forward for the toe and f = −heel_back for the heel.  This is the only
place the planner writes that expression; tests check it against
``LegModel.planar`` point by point.

* **Knee, given the ankle:** z = 0 ⇔ A cos s + B sin s = C with
  A = −L_s + f sin θa − a_h cos θa, B = f cos θa + a_h sin θa, C = L_t cos θh − z_h,
  so s = atan2(B, A) ± acos(C / √(A² + B²)) and θk = θh − s.
* **Ankle, given the knee:** z = 0 ⇔ f sin φ − a_h cos φ = C' with
  C' = L_t cos θh + L_s cos s − z_h; with R = √(f² + a_h²), β = atan2(a_h, f),
  φ = β + asin(C'/R) or β + π − asin(C'/R), and θa = φ − s.

Each contact thus has up to two solutions.  A root where ∂z/∂θ > 0 is a
*lower* bound (the joint may not cross it from above: below it the point is
under ground); ∂z/∂θ < 0 makes an *upper* bound.  A ``margin`` (m) asks for
z ≥ margin instead of z ≥ 0, which is the same as lowering the hip by it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.leg_model import LegParams

POINTS = ("toe", "heel")


def _foot_offset(p: LegParams, point: str) -> float:
    if point == "toe":
        return p.toe_forward_m
    if point == "heel":
        return -p.heel_back_m
    raise ValueError(f"unknown contact point {point!r}; expected 'toe' or 'heel'")


def point_height(p: LegParams, thigh, hip_h, knee, ankle, point: str) -> np.ndarray:
    """Height z (m) of the toe or heel above the ground, vectorised."""
    f = _foot_offset(p, point)
    s = np.asarray(thigh) - np.asarray(knee)
    phi = s + np.asarray(ankle)
    return (np.asarray(hip_h) - p.thigh_length_m * np.cos(thigh) - p.shank_length_m * np.cos(s)
            + f * np.sin(phi) - p.ankle_height_m * np.cos(phi))


def point_height_grad(p: LegParams, thigh, hip_h, knee, ankle, point: str):
    """(∂z/∂θk, ∂z/∂θa, ∂z/∂θh); ∂z/∂z_h = 1."""
    f = _foot_offset(p, point)
    thigh = np.asarray(thigh, float)
    s = thigh - np.asarray(knee)
    phi = s + np.asarray(ankle)
    dphi = f * np.cos(phi) + p.ankle_height_m * np.sin(phi)      # ∂/∂φ of the foot terms
    dz_ds = p.shank_length_m * np.sin(s) + dphi
    dz_dknee = -dz_ds
    dz_dankle = dphi
    dz_dthigh = p.thigh_length_m * np.sin(thigh) + dz_ds
    return dz_dknee, dz_dankle, dz_dthigh


def _wrap(x: np.ndarray, centre: float) -> np.ndarray:
    return (x - centre + np.pi) % (2 * np.pi) - np.pi + centre


@dataclass
class ContactRoots:
    """Per sample, the lower and upper bound of one contact (NaN where that root does not exist)."""

    lower: np.ndarray   # (N,) rad
    upper: np.ndarray   # (N,) rad
    always_clear: np.ndarray  # (N,) no root, and the point is above ground at every angle
    never_clear: np.ndarray   # (N,) no root, and the point is below ground at every angle


def _classify(roots: np.ndarray, slopes: np.ndarray, exists: np.ndarray, z_any: np.ndarray) -> ContactRoots:
    # At a transversal crossing one root rises through z = 0 and the other falls.
    first_lower = slopes[:, 0] > 0
    lo = np.where(first_lower, roots[:, 0], roots[:, 1])
    up = np.where(first_lower, roots[:, 1], roots[:, 0])
    nan = np.nan
    lo = np.where(exists, lo, nan)
    up = np.where(exists, up, nan)
    return ContactRoots(lo, up, ~exists & (z_any >= 0), ~exists & (z_any < 0))


def knee_roots(p: LegParams, thigh, hip_h, ankle, point: str, centre: float, margin=0.0) -> ContactRoots:
    """Eq. 27/28 for the knee given the ankle; roots wrapped into [centre − π, centre + π)."""
    f = _foot_offset(p, point)
    thigh = np.asarray(thigh, float).reshape(-1)
    ankle = np.asarray(ankle, float) + np.zeros_like(thigh)
    zh = np.asarray(hip_h, float) - margin + np.zeros_like(thigh)
    ca, sa = np.cos(ankle), np.sin(ankle)
    ah = p.ankle_height_m
    A = -p.shank_length_m + f * sa - ah * ca
    B = f * ca + ah * sa
    C = p.thigh_length_m * np.cos(thigh) - zh
    ratio = C / np.hypot(A, B)
    exists = np.abs(ratio) <= 1.0
    d = np.arccos(np.clip(ratio, -1.0, 1.0))
    base = thigh - np.arctan2(B, A)
    roots = _wrap(np.stack([base - d, base + d], axis=1), centre)
    # ∂z/∂θk = −(L_s sin s + f cos φ + a_h sin φ); its sign at the first root decides the kind
    s0 = thigh - roots[:, 0]
    phi0 = s0 + ankle
    slope0 = -(p.shank_length_m * np.sin(s0) + f * np.cos(phi0) + ah * np.sin(phi0))
    z_any = point_height(p, thigh, zh, centre, ankle, point)
    return _classify(roots, slope0[:, None], exists, z_any)


def ankle_roots(p: LegParams, thigh, hip_h, knee, point: str, centre: float, margin=0.0) -> ContactRoots:
    """Eq. 27/28 for the ankle given the knee; roots wrapped into [centre − π, centre + π)."""
    f = _foot_offset(p, point)
    thigh = np.asarray(thigh, float).reshape(-1)
    knee = np.asarray(knee, float) + np.zeros_like(thigh)
    zh = np.asarray(hip_h, float) - margin + np.zeros_like(thigh)
    s = thigh - knee
    ah = p.ankle_height_m
    Cp = p.thigh_length_m * np.cos(thigh) + p.shank_length_m * np.cos(s) - zh
    ratio = Cp / float(np.hypot(f, ah))
    exists = np.abs(ratio) <= 1.0
    a = np.arcsin(np.clip(ratio, -1.0, 1.0))
    beta = float(np.arctan2(ah, f))
    phi = np.stack([beta + a, beta + np.pi - a], axis=1)
    roots = _wrap(phi - s[:, None], centre)
    # ∂z/∂θa = f cos φ + a_h sin φ at the first root
    slope0 = f * np.cos(phi[:, 0]) + ah * np.sin(phi[:, 0])
    z_any = point_height(p, thigh, zh, knee, centre, point)
    return _classify(roots, slope0[:, None], exists, z_any)


@dataclass
class JointBoundSet:
    """IK bounds of one joint at the sample times and the valid angle intervals they leave.

    ``intervals_lo/hi`` are (N, M) arrays, NaN-padded, ascending: the valid
    angle sets inside the joint limits where both toe and heel clear the ground.
    """

    joint: str
    ground: np.ndarray      # (N,) ground constraints active at this sample
    toe: ContactRoots
    heel: ContactRoots
    intervals_lo: np.ndarray
    intervals_hi: np.ndarray

    def count(self) -> np.ndarray:
        return np.sum(~np.isnan(self.intervals_lo), axis=1)


def joint_bounds(p: LegParams, joint: str, thigh, hip_h, other, lo: float, hi: float,
                 ground: np.ndarray, margin=0.0) -> JointBoundSet:
    """Toe and heel bounds for ``joint`` ('knee' or 'ankle') and the valid intervals in [lo, hi].

    ``other`` is the other joint's angle at each sample; ``ground`` masks the
    samples where ground constraints apply (the first half of the remaining
    swing); ``margin`` (scalar or per sample, m) is the required clearance.
    """
    if joint not in ("knee", "ankle"):
        raise ValueError(f"joint must be 'knee' or 'ankle', got {joint!r}")
    thigh = np.asarray(thigh, float).reshape(-1)
    n = thigh.size
    zeros = np.zeros(n)
    hip_h = np.asarray(hip_h, float) + zeros
    other = np.asarray(other, float) + zeros
    margin = np.asarray(margin, float) + zeros
    ground = np.asarray(ground, bool) | np.zeros(n, bool)
    centre = 0.5 * (lo + hi)
    fn = knee_roots if joint == "knee" else ankle_roots
    toe = fn(p, thigh, hip_h, other, "toe", centre, margin)
    heel = fn(p, thigh, hip_h, other, "heel", centre, margin)

    # Elementary intervals between every candidate breakpoint, each tested at its midpoint:
    # this is the "sort the bounds and take regions between successive bounds" step.
    cand = np.stack([toe.lower, toe.upper, heel.lower, heel.upper], axis=1)
    with np.errstate(invalid="ignore"):
        keep = ground[:, None] & (cand > lo) & (cand < hi)
    cand = np.where(keep, cand, hi)
    pts = np.empty((n, 6))
    pts[:, 0] = lo
    pts[:, 1:5] = cand
    pts[:, 5] = hi
    pts.sort(axis=1)
    a, b = pts[:, :-1], pts[:, 1:]
    mid = 0.5 * (a + b)
    zeff = (hip_h - margin)[:, None]
    th = thigh[:, None]
    oth = other[:, None]
    # toe and heel heights at the midpoints, sharing the trigonometry
    if joint == "knee":
        s = th - mid
        phi = s + oth
    else:
        s = th - oth
        phi = s + mid
    sp, cp = np.sin(phi), np.cos(phi)
    base = zeff - p.thigh_length_m * np.cos(th) - p.shank_length_m * np.cos(s) - p.ankle_height_m * cp
    zt = base + p.toe_forward_m * sp
    zl = base - p.heel_back_m * sp
    ok = (b > a) & (~ground[:, None] | ((zt >= 0) & (zl >= 0)))
    # merge runs of valid elementary intervals, then compact them to the left (vectorised)
    prev = np.zeros_like(ok)
    prev[:, 1:] = ok[:, :-1]
    nxt = np.zeros_like(ok)
    nxt[:, :-1] = ok[:, 1:]
    starts = ok & ~prev
    ends = ok & ~nxt
    order_s = np.argsort(~starts, axis=1, kind="stable")
    order_e = np.argsort(~ends, axis=1, kind="stable")
    cnt = starts.sum(axis=1)
    width = max(1, int(cnt.max(initial=0)))
    cols = np.arange(width)[None, :]
    valid = cols < cnt[:, None]
    ilo = np.where(valid, np.take_along_axis(a, order_s[:, :width], axis=1), np.nan)
    ihi = np.where(valid, np.take_along_axis(b, order_e[:, :width], axis=1), np.nan)
    return JointBoundSet(joint, ground.copy(), toe, heel, ilo, ihi)
