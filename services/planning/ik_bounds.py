"""Closed-form IK ground-contact bounds (paper eqs. 27–28).

For a predicted thigh angle θh and hip height z_h at each sample time, and the
other joint's planned angle there, find the angles of the planned joint at
which the toe (eq. 27) or the heel (eq. 28) touches the ground z = 0.

The planar kinematics are those of :mod:`services.common.leg_model` (``point_height``,
next to :meth:`LegModel.planar`): with shank angle s = θh − θk and foot pitch φ = s + θa, a
foot point at (f forward, −a_h down) of the ankle has height

    z = z_h − L_t cos θh − L_s cos s + f sin φ − a_h cos φ,

f = toe_forward for the toe and f = −heel_back for the heel.  This module solves that
expression for one joint (below); its one evaluation of it, the interval test at the
midpoints in :func:`joint_bounds`, is a fused form of ``leg_model.foot_heights`` checked
against it in tests/planning/test_ik_regions.py.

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
from functools import lru_cache

import numpy as np

from services.common.leg_model import LegParams, foot_offset, point_height

POINTS = ("toe", "heel")


def _wrap(x: np.ndarray, centre: float) -> np.ndarray:
    return (x - centre + np.pi) % (2 * np.pi) - np.pi + centre


@dataclass
class ContactRoots:
    """Per sample, the lower and upper bound of one contact (NaN where that root does not exist)."""

    lower: np.ndarray   # (N,) rad
    upper: np.ndarray   # (N,) rad
    always_clear: np.ndarray  # (N,) no root, and the point is above ground at every angle
    never_clear: np.ndarray   # (N,) no root, and the point is below ground at every angle


@lru_cache(maxsize=16)
def _feet_of(p: LegParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    F = np.array([p.toe_forward_m, -p.heel_back_m])
    return F, np.hypot(F, p.ankle_height_m), np.arctan2(p.ankle_height_m, F)


_FEET_LAST: list = [None]


def _feet(p: LegParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Foot-point offsets f (toe, heel), and R = √(f² + a_h²), β = atan2(a_h, f) for the ankle solution.

    The last leg's answer is kept by identity (one (leg, answer) pair, swapped atomically):
    hashing the parameter dataclass for the cache costs more than the look-up saves."""
    last = _FEET_LAST[0]
    if last is None or last[0] is not p:
        last = (p, _feet_of(p))
        _FEET_LAST[0] = last
    return last[1]


def _roots_both(p: LegParams, joint: str, thigh, hip_eff, other, centre: float, parts: dict | None = None):
    """Roots for toe and heel at once: (lower, upper, exists), each (N, 2), columns toe, heel.

    ``hip_eff`` is the hip height less the required clearance.  One root rises through
    z = 0 (a lower bound) and the other falls (an upper bound); the sign of ∂z/∂θ at
    the first root tells which is which.  ``parts``, if given, receives the terms the
    interval test of :func:`joint_bounds` shares (L_t cos θh, and cos s for the ankle).
    """
    F, R, beta = _feet(p)
    th = thigh[:, None]
    ah = p.ankle_height_m
    lt_cos = p.thigh_length_m * np.cos(th)
    # r[:, :2] = first roots (toe, heel), r[:, 2:] = second roots, wrapped in place below
    r = np.empty((thigh.shape[0], 4))
    if joint == "knee":
        a = other[:, None]
        ca, sa = np.cos(a), np.sin(a)
        A = (F * sa - ah * ca) - p.shank_length_m
        B = F * ca + ah * sa
        ratio = (lt_cos - hip_eff[:, None]) / np.hypot(A, B)
        d = np.arccos(np.minimum(np.maximum(ratio, -1.0), 1.0))
        base = th - np.arctan2(B, A)
        np.subtract(base, d, out=r[:, :2])
        np.add(base, d, out=r[:, 2:])
    else:
        s = th - other[:, None]
        ls_cos = p.shank_length_m * np.cos(s)
        if parts is not None:
            parts["ls_cos"] = ls_cos
        ratio = (lt_cos + ls_cos - hip_eff[:, None]) / R
        asn = np.arcsin(np.minimum(np.maximum(ratio, -1.0), 1.0))
        phi0 = beta + asn
        np.subtract(phi0, s, out=r[:, :2])
        np.subtract((beta + np.pi) - asn, s, out=r[:, 2:])
    # _wrap(x, centre) = (x − centre + π) mod 2π − π + centre, the same steps in place
    r -= centre
    r += np.pi
    np.remainder(r, 2 * np.pi, out=r)
    r -= np.pi
    r += centre
    r0, r1 = r[:, :2], r[:, 2:]
    exists = np.abs(ratio) <= 1.0
    # Which root is the lower bound: the sign of ∂z/∂θ at the first root.  Writing the height
    # as R cos(s − ψ) (knee) or R sin(φ − β) (ankle), that slope is R sin d (knee, d = acos ratio)
    # or R cos(asin ratio) (ankle): positive unless the roots touch (d = 0 or π, |ratio| = 1).
    # Only near a touch, where the computed slope is round-off, is it evaluated (as before);
    # elsewhere its value is certainly positive (margin ≥ R·1e-6 against errors ~1e-15).
    if joint == "knee":
        near = (d < 1e-6) | (d > np.pi - 1e-6)
    else:
        near = np.abs(asn) > 0.5 * np.pi - 1e-6
    near &= exists
    if near.any():
        if joint == "knee":
            # ∂z/∂θk = −(L_s sin s + f cos φ + a_h sin φ) > 0 at the first root ⇔ the bracket < 0
            s0 = th - r0
            phi0 = s0 + a
            rising = (p.shank_length_m * np.sin(s0) + F * np.cos(phi0) + ah * np.sin(phi0)) < 0
        else:
            rising = F * np.cos(phi0) + ah * np.sin(phi0) > 0
        rising |= ~near
        lower = np.where(rising, r0, r1)
        upper = np.where(rising, r1, r0)
        gone = ~exists
        lower[gone] = np.nan
        upper[gone] = np.nan
    else:
        lower = np.where(exists, r0, np.nan)
        upper = np.where(exists, r1, np.nan)
    if parts is not None:
        parts["lt_cos"] = lt_cos
    return lower, upper, exists


def _contact(p, joint, thigh, hip_h, other, point, centre, margin) -> ContactRoots:
    thigh = np.asarray(thigh, float).reshape(-1)
    zeros = np.zeros_like(thigh)
    other = np.asarray(other, float) + zeros
    zeff = np.asarray(hip_h, float) - margin + zeros
    lower, upper, exists = _roots_both(p, joint, thigh, zeff, other, centre)
    foot_offset(p, point)  # refuses an unknown point by name
    j = POINTS.index(point)
    z_any = (point_height(p, thigh, zeff, centre, other, point) if joint == "knee"
             else point_height(p, thigh, zeff, other, centre, point))
    ex = exists[:, j]
    return ContactRoots(lower[:, j], upper[:, j], ~ex & (z_any >= 0), ~ex & (z_any < 0))


def knee_roots(p: LegParams, thigh, hip_h, ankle, point: str, centre: float, margin=0.0) -> ContactRoots:
    """Eq. 27/28 for the knee given the ankle; roots wrapped into [centre − π, centre + π)."""
    return _contact(p, "knee", thigh, hip_h, ankle, point, centre, margin)


def ankle_roots(p: LegParams, thigh, hip_h, knee, point: str, centre: float, margin=0.0) -> ContactRoots:
    """Eq. 27/28 for the ankle given the knee; roots wrapped into [centre − π, centre + π)."""
    return _contact(p, "ankle", thigh, hip_h, knee, point, centre, margin)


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


def run_tables(width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every pattern of ``width`` valid / invalid elementary intervals (bit j of the code = interval j):
    the number of runs of valid intervals, and the first run's first and last interval (0 without a run).

    :func:`joint_bounds` reads the common one-interval case from these instead of merging runs."""
    codes = np.arange(1 << width)
    bits = (codes[:, None] >> np.arange(width)) & 1                     # (2^width, width)
    left = np.zeros_like(bits)
    left[:, 1:] = bits[:, :-1]
    right = np.zeros_like(bits)
    right[:, :-1] = bits[:, 1:]
    starts = bits & ~left & 1
    ends = bits & ~right & 1
    runs = starts.sum(axis=1)
    first = np.where(runs > 0, starts.argmax(axis=1), 0)
    first_end = np.where(runs > 0, ends.argmax(axis=1), 0)
    return runs.astype(np.intp), first.astype(np.intp), first_end.astype(np.intp)


# Breakpoints per sample: the joint limits and a lower and an upper root per contact point, so
# 2 + 2·len(POINTS) of them bound 1 + 2·len(POINTS) elementary intervals.
N_INTERVALS = 1 + 2 * len(POINTS)
_RUNS, _FIRST, _FIRST_END = run_tables(N_INTERVALS)
_BIT = 1 << np.arange(N_INTERVALS)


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
    zeff = np.asarray(hip_h, float) - margin
    if zeff.shape != (n,):
        zeff = zeff + np.zeros(n)
    other = np.asarray(other, float)
    if other.shape != (n,):
        other = other + np.zeros(n)
    ground = np.asarray(ground, bool)
    ground = ground.copy() if ground.shape == (n,) else ground | np.zeros(n, bool)
    centre = 0.5 * (lo + hi)
    parts: dict = {}
    lower, upper, _ = _roots_both(p, joint, thigh, zeff, other, centre, parts)
    # no-root samples are all-clear or all-blocked; the midpoint test below tells which
    nan_c = np.zeros(n, bool)
    toe = ContactRoots(lower[:, 0], upper[:, 0], nan_c, nan_c)
    heel = ContactRoots(lower[:, 1], upper[:, 1], nan_c, nan_c)

    # Elementary intervals between every candidate breakpoint, each tested at its midpoint:
    # this is the "sort the bounds and take regions between successive bounds" step.
    pts = np.empty((n, N_INTERVALS + 1))
    pts[:, 0] = lo
    inner = pts[:, 1:N_INTERVALS]
    inner[:, :len(POINTS)] = lower
    inner[:, len(POINTS):] = upper
    # candidates outside (lo, hi), NaN (no root) or at samples without ground rows collapse onto hi
    # (comparisons with NaN are False, and quiet: no errstate needed)
    keep = (inner > lo) & (inner < hi)
    keep &= ground[:, None]
    np.copyto(inner, hi, where=~keep)
    pts[:, N_INTERVALS] = hi
    pts.sort(axis=1)
    a, b = pts[:, :-1], pts[:, 1:]
    mid = a + b
    mid *= 0.5
    th = thigh[:, None]
    # toe and heel heights at the midpoints, sharing the trigonometry
    if joint == "knee":
        s = th - mid
        phi = s + other[:, None]
        ls_cos = p.shank_length_m * np.cos(s)
    else:
        s = th - other[:, None]
        phi = s + mid
        ls_cos = parts["ls_cos"]
    sp = np.sin(phi)
    # samples without ground rows: an infinite hip clears every midpoint (ok = nonempty only)
    zg = np.where(ground, zeff, np.inf)[:, None]
    base = ((zg - parts["lt_cos"]) - ls_cos) - p.ankle_height_m * np.cos(phi)
    # toe clear ⇔ base + f_t sin φ ≥ 0 ⇔ base ≥ −(f_t sin φ) (a rounded sum has its exact sign);
    # heel clear ⇔ base − h_b sin φ ≥ 0 ⇔ base ≥ h_b sin φ: both ⇔ base ≥ the larger
    ok = base >= np.maximum(-(p.toe_forward_m * sp), p.heel_back_m * sp)
    ok &= b > a
    # merge runs of valid elementary intervals, then compact them to the left
    # the pattern of valid intervals as one number per sample (bit j = interval j)
    code = np.packbits(ok, axis=1, bitorder="little")[:, 0] if N_INTERVALS <= 8 else ok @ _BIT
    runs = _RUNS[code]
    width = max(1, int(runs.max()))
    if width == 1:
        # the common case: one interval per sample, its ends from the run's first and last column
        rows = np.arange(n)
        ilo = a[rows, _FIRST[code]]
        ihi = b[rows, _FIRST_END[code]]
        empty = runs == 0
        ilo[empty] = np.nan
        ihi[empty] = np.nan
        ilo = ilo[:, None]
        ihi = ihi[:, None]
    else:
        starts = ok.copy()
        starts[:, 1:] &= ~ok[:, :-1]
        ends = ok.copy()
        ends[:, :-1] &= ~ok[:, 1:]
        cnt = starts.sum(axis=1)
        order_s = np.argsort(~starts, axis=1, kind="stable")[:, :width]
        order_e = np.argsort(~ends, axis=1, kind="stable")[:, :width]
        valid = np.arange(width)[None, :] < cnt[:, None]
        ilo = np.where(valid, np.take_along_axis(a, order_s, axis=1), np.nan)
        ihi = np.where(valid, np.take_along_axis(b, order_e, axis=1), np.nan)
    return JointBoundSet(joint, ground, toe, heel, ilo, ihi)


def clip_intervals(lo: np.ndarray, hi: np.ndarray, floor: np.ndarray, ceil: np.ndarray):
    """Intersect each sample's valid intervals (N, M; NaN-padded, ascending) with [floor, ceil] (N,).

    ±inf leaves a side free (a scalar applies to every sample).  Intervals left empty are dropped and the rest compacted to
    the left, so the result has the layout :func:`joint_bounds` produces.
    """
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    floor = np.asarray(floor, float)
    ceil = np.asarray(ceil, float)
    L = np.maximum(lo, floor[:, None] if floor.ndim else floor)
    H = np.minimum(hi, ceil[:, None] if ceil.ndim else ceil)
    valid = H > L                     # False where NaN
    valid &= ~np.isnan(lo)
    gone = ~valid
    L[gone] = np.nan
    H[gone] = np.nan
    if lo.shape[1] == 1:
        return L, H          # one column: nothing to compact
    order = np.argsort(gone, axis=1, kind="stable")
    rows = np.arange(lo.shape[0])[:, None]
    width = max(1, int(valid.sum(axis=1).max()))
    return L[rows, order][:, :width], H[rows, order][:, :width]


def joint_bounds_compiled(p: LegParams, joint: str, thigh, hip_h, other, lo: float, hi: float,
                          ground: np.ndarray, margin=0.0) -> JointBoundSet:
    """:func:`joint_bounds` on the compiled kernel (:mod:`services.planning.kernel_ik`): the same
    :class:`JointBoundSet`, one compiled loop over the samples instead of ~40 numpy calls."""
    from services.planning.kernel_ik import joint_bounds_kernel

    if joint not in ("knee", "ankle"):
        raise ValueError(f"joint must be 'knee' or 'ankle', got {joint!r}")
    thigh = np.ascontiguousarray(thigh, float).reshape(-1)
    n = thigh.size
    zeff = np.asarray(hip_h, float) - margin
    zeff = np.ascontiguousarray(zeff if zeff.shape == (n,) else zeff + np.zeros(n))
    other = np.asarray(other, float)
    other = np.ascontiguousarray(other if other.shape == (n,) else other + np.zeros(n))
    ground = np.asarray(ground, bool)
    ground = ground.copy() if ground.shape == (n,) else ground | np.zeros(n, bool)
    leg = _leg_consts(p)
    lower, upper = np.empty((n, 2)), np.empty((n, 2))
    ilo, ihi = np.empty((n, 3)), np.empty((n, 3))
    width = joint_bounds_kernel(joint == "knee", thigh, zeff, other, ground, float(lo), float(hi), leg, lower, upper,
                                ilo, ihi)
    nan_c = np.zeros(n, bool)
    return JointBoundSet(joint, ground, ContactRoots(lower[:, 0], upper[:, 0], nan_c, nan_c),
                         ContactRoots(lower[:, 1], upper[:, 1], nan_c, nan_c), ilo[:, :width], ihi[:, :width])


_LEG_LAST: list = [None]


def _leg_consts(p: LegParams) -> np.ndarray:
    """(L_t, L_s, a_h, toe_forward, heel_back) of the last leg seen (kept by identity, as :func:`_feet`)."""
    last = _LEG_LAST[0]
    if last is None or last[0] is not p:
        last = (p, np.array([p.thigh_length_m, p.shank_length_m, p.ankle_height_m, p.toe_forward_m, p.heel_back_m]))
        _LEG_LAST[0] = last
    return last[1]
