"""Compiled twin of :func:`services.planning.ik_bounds.joint_bounds` (paper eqs. 27–29), one loop over the samples.

Per sample: the toe and heel roots of z = 0 for one joint given the other (eqs. 27–28: the knee's
A cos s + B sin s = C, the ankle's f sin φ − a_h cos φ = C'), wrapped about the limits' centre, which is the
lower and which the upper bound (the slope's sign, evaluated only near a touch), then the elementary
intervals between the sorted breakpoints, each tested at its midpoint for toe and heel clearance, and the
runs of valid intervals merged (eq. 29's valid set).  The same formulas and decisions as the numpy reference;
``tests/planning/test_kernel_ik.py`` checks the two agree.
"""
from __future__ import annotations

import math

import numpy as np

from services.common.jit import njit

NI = 5                  # elementary intervals: 2 + 2·2 breakpoints (the limits, a lower and an upper per point)


@njit
def _roots(knee, th, zeff, oth, Lt, Ls, ah, F0, F1, R0, R1, b0, b1, centre, lower, upper, lt_cos_out, ls_cos_out):
    """Lower and upper roots of toe (0) and heel (1) for one sample (NaN where none); ``_roots_both``."""
    lt_cos = Lt * math.cos(th)
    lt_cos_out[0] = lt_cos
    for j in range(2):
        F = F0 if j == 0 else F1
        if knee:
            ca, sa = math.cos(oth), math.sin(oth)
            A = (F * sa - ah * ca) - Ls
            B = F * ca + ah * sa
            ratio = (lt_cos - zeff) / math.hypot(A, B)
            d = math.acos(min(max(ratio, -1.0), 1.0))
            base = th - math.atan2(B, A)
            r0, r1 = base - d, base + d
            near = (d < 1e-6) or (d > math.pi - 1e-6)
        else:
            s = th - oth
            ls_cos = Ls * math.cos(s)
            ls_cos_out[0] = ls_cos
            R = R0 if j == 0 else R1
            beta = b0 if j == 0 else b1
            ratio = (lt_cos + ls_cos - zeff) / R
            asn = math.asin(min(max(ratio, -1.0), 1.0))
            phi0 = beta + asn
            r0 = phi0 - s
            r1 = ((beta + math.pi) - asn) - s
            near = abs(asn) > 0.5 * math.pi - 1e-6
        tp = 2 * math.pi
        r0 = ((((r0 - centre) + math.pi) % tp) - math.pi) + centre
        r1 = ((((r1 - centre) + math.pi) % tp) - math.pi) + centre
        exists = abs(ratio) <= 1.0
        if not exists:
            lower[j] = math.nan
            upper[j] = math.nan
            continue
        rising = True
        if near:
            if knee:
                s0 = th - r0
                p0 = s0 + oth
                rising = (Ls * math.sin(s0) + F * math.cos(p0) + ah * math.sin(p0)) < 0
            else:
                rising = F * math.cos(phi0) + ah * math.sin(phi0) > 0
        if rising:
            lower[j], upper[j] = r0, r1
        else:
            lower[j], upper[j] = r1, r0


@njit
def joint_bounds_kernel(knee, thigh, zeff, other, ground, lo, hi, leg, lower, upper, ilo, ihi):
    """:func:`~services.planning.ik_bounds.joint_bounds` into preallocated arrays: ``lower``/``upper`` (n, 2) the
    roots (toe, heel), ``ilo``/``ihi`` (n, 3) the valid intervals, NaN-padded, left-compacted.  ``leg``:
    (L_t, L_s, a_h, toe_forward, heel_back).  Returns the number of interval columns used (≥ 1)."""
    Lt, Ls, ah, ft, hb = leg[0], leg[1], leg[2], leg[3], leg[4]
    F0, F1 = ft, -hb
    R0, R1 = math.hypot(F0, ah), math.hypot(F1, ah)
    b0, b1 = math.atan2(ah, F0), math.atan2(ah, F1)
    centre = 0.5 * (lo + hi)
    n = thigh.shape[0]
    width = 1
    pts = np.empty(NI + 1)
    ok = np.empty(NI, np.bool_)
    lt = np.empty(1)
    lsc = np.empty(1)
    lw = np.empty(2)
    up = np.empty(2)
    for i in range(n):
        th, ze, oth = thigh[i], zeff[i], other[i]
        _roots(knee, th, ze, oth, Lt, Ls, ah, F0, F1, R0, R1, b0, b1, centre, lw, up, lt, lsc)
        lower[i, 0], lower[i, 1] = lw[0], lw[1]
        upper[i, 0], upper[i, 1] = up[0], up[1]
        pts[0] = lo
        pts[1], pts[2], pts[3], pts[4] = lw[0], lw[1], up[0], up[1]
        g = ground[i]
        for k in range(1, NI):
            v = pts[k]
            if not (v > lo and v < hi and g):        # NaN, outside (lo, hi), or no ground rows: onto hi
                pts[k] = hi
        pts[NI] = hi
        pts[:] = np.sort(pts)
        zg = ze if g else math.inf
        for k in range(NI):
            a, b = pts[k], pts[k + 1]
            mid = (a + b) * 0.5
            if knee:
                s = th - mid
                phi = s + oth
                ls_cos = Ls * math.cos(s)
            else:
                s = th - oth
                phi = s + mid
                ls_cos = lsc[0]
            sp = math.sin(phi)
            base = ((zg - lt[0]) - ls_cos) - ah * math.cos(phi)
            ok[k] = (base >= max(-(ft * sp), hb * sp)) and b > a
        # runs of valid elementary intervals, compacted to the left
        m = 0
        k = 0
        while k < NI:
            if ok[k]:
                k0 = k
                while k + 1 < NI and ok[k + 1]:
                    k += 1
                if m < ilo.shape[1]:
                    ilo[i, m] = pts[k0]
                    ihi[i, m] = pts[k + 1]
                m += 1
            k += 1
        for c in range(m, ilo.shape[1]):
            ilo[i, c] = math.nan
            ihi[i, c] = math.nan
        if m > width:
            width = m
    return width


def warm_up() -> None:
    z = np.zeros(2)
    out = np.zeros((2, 2))
    iv = np.zeros((2, 3))
    for knee in (True, False):
        joint_bounds_kernel(knee, z, z + 1.0, z, np.ones(2, np.bool_), -0.1, 1.0, np.ones(5), out, out.copy(), iv,
                            iv.copy())
