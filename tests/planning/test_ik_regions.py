"""IK bounds (eqs. 27–28) against brute-force LegModel kinematics; regions and Dijkstra on hand-built cases."""
import math

import numpy as np
import pytest

from services.common.leg_model import LegModel
from services.common.leg_model import point_height
from services.planning.ik_bounds import ankle_roots, joint_bounds, knee_roots
from services.planning.regions import apply_buffer, build_regions, choose_path

D = math.radians
MODEL = LegModel()
P = MODEL.params


def _configs(seed, n=60):
    rng = np.random.default_rng(seed)
    return (rng.uniform(D(-20), D(35), n), rng.uniform(0.70, 0.95, n),
            rng.uniform(D(0), D(110), n), rng.uniform(D(-30), D(25), n))


def test_point_height_matches_leg_model():
    th, zh, k, a = _configs(0)
    pts = MODEL.planar(th, zh, k, a)
    for pt in ("toe", "heel"):
        np.testing.assert_allclose(point_height(P, th, zh, k, a, pt), pts[pt][:, 2], atol=1e-12)


def _brute_roots(fn_z, lo, hi, n=2001):
    """Sign changes of z on a fine grid, refined by bisection: (angle, rising?)."""
    g = np.linspace(lo, hi, n)
    z = fn_z(g)
    out = []
    for i in np.flatnonzero(np.sign(z[:-1]) != np.sign(z[1:])):
        a, b = g[i], g[i + 1]
        for _ in range(40):
            m = 0.5 * (a + b)
            if np.sign(fn_z(np.array([m]))[0]) == np.sign(fn_z(np.array([a]))[0]):
                a = m
            else:
                b = m
        out.append((0.5 * (a + b), z[i + 1] > z[i]))
    return out


@pytest.mark.parametrize("joint", ["knee", "ankle"])
@pytest.mark.parametrize("point", ["toe", "heel"])
def test_closed_form_roots_match_brute_force(joint, point):
    th, zh, k, a = _configs(1 if joint == "knee" else 2, 40)
    # search the whole circle around the joint's range, so no root is missed
    lo, hi = (D(-150), D(210)) if joint == "knee" else (D(-180) + D(-2.5), D(180) + D(-2.5))
    centre = 0.5 * (lo + hi)
    fn = knee_roots if joint == "knee" else ankle_roots
    r = fn(P, th, zh, a if joint == "knee" else k, point, centre)
    checked = 0
    for i in range(th.size):
        if joint == "knee":
            zf = lambda q, i=i: MODEL.planar(th[i], zh[i], q, a[i])[point][..., 2]  # noqa: E731
        else:
            zf = lambda q, i=i: MODEL.planar(th[i], zh[i], k[i], q)[point][..., 2]  # noqa: E731
        brute = _brute_roots(zf, lo, hi - 1e-9)
        got = [x for x in (r.lower[i], r.upper[i]) if not np.isnan(x)]
        assert len(got) == len(brute), (i, got, brute)
        for ang, rising in brute:
            ref = r.lower[i] if rising else r.upper[i]
            assert ref == pytest.approx(ang, abs=1e-7)
            checked += 1
        if not brute:
            # no root: the closed form must agree on which side of the ground the point is
            assert bool(r.always_clear[i]) == bool(zf(np.array([centre]))[0] >= 0)
    assert checked >= 20


@pytest.mark.parametrize("joint", ["knee", "ankle"])
def test_valid_intervals_are_exactly_where_both_points_clear(joint):
    th, zh, k, a = _configs(3, 50)
    lo, hi = (0.0, D(120)) if joint == "knee" else (D(-30), D(25))
    ground = np.arange(th.size) % 5 != 0          # some samples without ground constraints
    margin = 0.01
    other = a if joint == "knee" else k
    b = joint_bounds(P, joint, th, zh, other, lo, hi, ground, margin)
    grid = np.linspace(lo, hi, 301)[1:-1]
    multi = 0
    for i in range(th.size):
        kk = grid if joint == "knee" else np.full_like(grid, k[i])
        aa = np.full_like(grid, a[i]) if joint == "knee" else grid
        pts = MODEL.planar(th[i], zh[i] - margin, kk, aa)
        clear = (pts["toe"][:, 2] >= 0) & (pts["heel"][:, 2] >= 0) if ground[i] else np.ones(grid.size, bool)
        L, H = b.intervals_lo[i], b.intervals_hi[i]
        inside = np.zeros(grid.size, bool)
        for l, h in zip(L[~np.isnan(L)], H[~np.isnan(H)]):
            inside |= (grid >= l) & (grid <= h)
        # away from the exact boundaries the two must agree
        near = np.zeros(grid.size, bool)
        for x in np.r_[L, H]:
            if not np.isnan(x):
                near |= np.abs(grid - x) < 1e-6
        assert np.array_equal(inside[~near], clear[~near]), i
        multi += int(np.sum(~np.isnan(L)) > 1)
    if joint == "knee":
        assert multi >= 1  # the knee samples include disjoint valid sets


def test_joint_bounds_rejects_unknown_joint():
    with pytest.raises(ValueError):
        joint_bounds(P, "hip", [0.0], [0.9], [0.0], 0, 1, [True])


# ------------------------------------------------------------------ regions
def _band(n, lo, hi):
    return np.full((n, 1), lo, float), np.full((n, 1), hi, float)


def test_single_band_is_one_region_and_buffer_follows_eq_29():
    ts = np.linspace(0.0, 0.4, 21)
    lo, hi = _band(21, 0.0, 2.0)
    rp = choose_path(ts, lo, hi, 0.5, 0.1, buffer0=D(5))
    assert rp.ok and rp.path == [0] and len(rp.regions) == 1
    buf = D(5) * np.sin(np.pi * ts / 0.4)
    np.testing.assert_allclose(rp.lower, buf, atol=1e-12)
    np.testing.assert_allclose(rp.upper, 2.0 - buf, atol=1e-12)


def test_buffer_is_capped_in_narrow_regions():
    ts = np.linspace(0, 1, 11)
    lo, up = apply_buffer(ts, np.zeros(11), np.full(11, D(4)), D(5), 0.0, 1.0, cap=0.4)
    assert np.all(lo <= up)
    assert lo[5] == pytest.approx(0.4 * D(4))


def _disjoint_case():
    """Stage 0: one band; stage 1: a narrow low band and a wide high band; stage 2: one band."""
    n = 15
    lo = np.full((n, 2), np.nan)
    hi = np.full((n, 2), np.nan)
    lo[:, 0], hi[:, 0] = 0.0, 2.0
    lo[5:10, 0], hi[5:10, 0] = 0.0, 0.3
    lo[5:10, 1], hi[5:10, 1] = 0.6, 2.0
    return np.linspace(0, 0.28, n), lo, hi


def test_disjoint_regions_and_dijkstra_prefers_low_angles():
    ts, lo, hi = _disjoint_case()
    regs = build_regions(lo, hi)
    assert [(r.stage, r.k0, r.k1) for r in regs] == [(0, 0, 5), (1, 5, 10), (1, 5, 10), (2, 10, 15)]
    rp = choose_path(ts, lo, hi, 0.5, 0.1, volume_weight=0.0)
    assert rp.ok and rp.path == [0, 1, 3]
    np.testing.assert_allclose(rp.raw_upper[5:10], 0.3)


def test_dijkstra_prefers_large_regions_when_volume_dominates():
    ts, lo, hi = _disjoint_case()
    rp = choose_path(ts, lo, hi, 0.5, 0.1, volume_weight=1e3)
    assert rp.path == [0, 2, 3]
    np.testing.assert_allclose(rp.raw_lower[5:10], 0.6)


def test_reference_angle_steers_the_choice():
    ts, lo, hi = _disjoint_case()
    rp = choose_path(ts, lo, hi, 0.5, 0.1, ref=np.full(ts.size, 1.5), volume_weight=0.0)
    assert rp.path == [0, 2, 3]


def test_chain_shortcut_agrees_with_dijkstra():
    ts = np.linspace(0, 0.3, 12)
    lo = np.full((12, 1), 0.0)
    hi = np.full((12, 1), 2.0)
    lo[4:8, 0] = 0.5   # a critical point where the bound jumps but still overlaps
    lo[8:, 0] = 0.0
    a = choose_path(ts, lo, hi, 0.2, 0.1)
    b = choose_path(ts, lo, hi, 0.2, 0.1, force_dijkstra=True)
    assert a.path == b.path and len(a.regions) == 1  # overlapping bands are one region
    lo[4:8, 0] = 2.5   # jump above the previous band: new stage, and no overlap
    hi[4:8, 0] = 3.0
    c = choose_path(ts, lo, hi, 0.2, 0.1, force_dijkstra=True)
    assert not c.ok and "overlapping" in c.reason


def test_no_valid_angle_means_no_path():
    ts, lo, hi = _disjoint_case()
    lo[7], hi[7] = np.nan, np.nan
    rp = choose_path(ts, lo, hi, 0.5, 0.1)
    assert not rp.ok and "sample 7" in rp.reason
    assert np.all(np.isnan(rp.lower))


def test_start_outside_every_region_enters_the_nearest():
    ts, lo, hi = _disjoint_case()
    lo[:5, 0] = 1.0
    rp = choose_path(ts, lo, hi, 0.5, 0.1)
    assert not rp.start_inside and rp.ok


def test_landing_angle_outside_final_regions():
    ts, lo, hi = _disjoint_case()
    rp = choose_path(ts, lo, hi, 0.5, 3.0)
    assert not rp.ok and "landing" in rp.reason


def test_vectorised_region_costs_match_per_region_costs():
    from services.planning.regions import _region_costs, region_cost
    ts, lo, hi = _disjoint_case()
    ref = np.linspace(0.2, 1.1, ts.size)
    regs = build_regions(lo, hi)
    dt = np.diff(ts)
    dts = np.append(dt, dt[-1])
    fast = _region_costs(regs, ts, lo, hi, ref, 0.7)
    for r, f in zip(regs, fast):
        avg, vol = region_cost(r, dts, ref, 0.7)
        assert f == pytest.approx(avg - vol, rel=1e-12, abs=1e-12)


def _run_tables_5bit():
    """The 32-entry table joint_bounds used to carry, hard-wired to five elementary intervals."""
    runs = np.zeros(32, np.intp)
    first = np.zeros(32, np.intp)
    first_end = np.zeros(32, np.intp)
    for code in range(32):
        bits = [(code >> j) & 1 for j in range(5)]
        starts = [j for j in range(5) if bits[j] and (j == 0 or not bits[j - 1])]
        ends = [j for j in range(5) if bits[j] and (j == 4 or not bits[j + 1])]
        runs[code] = len(starts)
        if starts:
            first[code], first_end[code] = starts[0], ends[0]
    return runs, first, first_end


def test_run_tables_are_the_old_five_interval_table_and_general():
    from services.planning.ik_bounds import N_INTERVALS, run_tables
    assert N_INTERVALS == 5
    for got, want in zip(run_tables(5), _run_tables_5bit()):
        np.testing.assert_array_equal(got, want)
    runs, first, first_end = run_tables(7)
    code = 0b1101110                     # runs at bits 1-3 and 5-6
    assert (runs[code], first[code], first_end[code]) == (2, 1, 3)
    assert runs[0] == 0 and runs[(1 << 7) - 1] == 1 and first_end[(1 << 7) - 1] == 6
