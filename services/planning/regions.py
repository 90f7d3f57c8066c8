"""Bounded regions, the region graph and Dijkstra (paper section II-C, Fig. 4 B/D, eq. 29).

Input: the valid angle intervals of one joint at each sample time (from
:func:`services.planning.ik_bounds.joint_bounds`).  The four steps of the paper:

1. **Critical points.**  A new *stage* starts at every sample where a bound
   activates or deactivates — where the number of valid intervals changes, or
   where an interval no longer overlaps its predecessor (it jumped).
2. **Regions.**  Within a stage, the j-th interval (sorted) at each sample forms
   region j: a band between a lower and an upper bound over that time span.
3. **Graph.**  Region a links to region b of the next stage when they overlap
   where they meet.  The edge weight is b's average squared angle (about a
   reference: 0 as in the paper, or the minimum-jerk baseline) minus b's volume
   (∫ width dt).  Every path crosses each stage once, so a constant shift that
   makes all weights positive (as Dijkstra needs) does not change the best path.
4. **Buffer (eq. 29).**  θ_buf = θ⁰_buf sin(π (t − t0)/(tf − t0)), added to lower
   bounds and subtracted from upper bounds, capped so a narrow region keeps
   a feasible band.

Dijkstra runs from a virtual source linked to the regions that contain the
current angle, to the last-stage region that contains the landing angle.  Every
edge goes from one stage to the next, so Dijkstra settles the nodes stage by
stage; :func:`_staged_dijkstra` does exactly that (same distances, summed in the
same order, same predecessors) without building a sparse matrix, and hands the
graph to ``scipy.sparse.csgraph.dijkstra`` when two predecessors tie exactly
(where the pick is scipy's) or when asked (``force_dijkstra``).  A single
unbroken band (one region) and a chain of single regions need no search at all.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra


@dataclass
class Region:
    stage: int
    k0: int          # first sample index (inclusive)
    k1: int          # last sample index (exclusive)
    lo: np.ndarray   # (k1 − k0,) rad
    hi: np.ndarray
    col: int = 0     # its column in the per-sample interval arrays

    def contains(self, k: int, theta: float) -> bool:
        i = k - self.k0
        return 0 <= i < self.lo.size and self.lo[i] <= theta <= self.hi[i]

    def distance(self, k: int, theta: float) -> float:
        i = k - self.k0
        return float(max(self.lo[i] - theta, theta - self.hi[i], 0.0))


@dataclass
class RegionPath:
    """The outcome: regions, the chosen path, and the per-sample bounds for the QP."""

    regions: list[Region]
    path: list[int]                 # region indices, in time order; empty if none exists
    lower: np.ndarray               # (N,) rad, buffered; NaN where no path
    upper: np.ndarray
    raw_lower: np.ndarray           # before the buffer
    raw_upper: np.ndarray
    start_inside: bool = True       # the current angle lies in a first-stage region
    reason: str = ""
    weights: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return bool(self.path)


def build_regions(lo: np.ndarray, hi: np.ndarray) -> list[Region]:
    """Steps 1–2: stages at critical points and the regions within them. ``lo, hi`` (N, M) NaN-padded."""
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    if lo.shape != hi.shape or lo.ndim != 2:
        raise ValueError(f"build_regions: lo and hi must be (N, M) of one shape, got {lo.shape}, {hi.shape}")
    n = lo.shape[0]
    counts = (~np.isnan(lo)).sum(axis=1).tolist()
    # plain lists: N ≈ 20 rows of ≤ 3 intervals, where numpy's per-call cost would dominate
    L, H = lo.tolist(), hi.tolist()
    cuts = [0]
    for k in range(1, n):
        c = counts[k]
        if c != counts[k - 1]:
            cuts.append(k)
            continue
        # same number of intervals: a new stage only if one of them jumped
        Lk, Hk, Lp, Hp = L[k], H[k], L[k - 1], H[k - 1]
        if any(Lk[j] > Hp[j] or Hk[j] < Lp[j] for j in range(c)):
            cuts.append(k)
    cuts.append(n)
    regions = []
    for s in range(len(cuts) - 1):
        k0, k1 = cuts[s], cuts[s + 1]
        for j in range(counts[k0]):
            regions.append(Region(s, k0, k1, lo[k0:k1, j].copy(), hi[k0:k1, j].copy(), j))
    return regions


def region_cost(r: Region, dts: np.ndarray, ref: np.ndarray, volume_weight: float) -> tuple[float, float]:
    """(average squared angle about ``ref`` over the region, its volume ∫ width dt); ``dts`` per sample."""
    lo, hi = r.lo, r.hi
    rr = ref[r.k0:r.k1]
    w = np.maximum(hi - lo, 1e-12)
    # mean of (θ − ref)² for θ uniform in [lo, hi]
    msq = ((hi - rr) ** 3 - (lo - rr) ** 3) / (3 * w)
    return float(msq.mean()), volume_weight * float(w @ dts[r.k0:r.k1])


def _nan_to_zero(x: np.ndarray) -> np.ndarray:
    """``np.nan_to_num(x)`` in place, without its wrapper's cost in the common NaN-only case."""
    x[np.isnan(x)] = 0.0
    if np.isinf(x).any():
        return np.nan_to_num(x)
    return x


def _region_costs(regions: list[Region], ts: np.ndarray, lo: np.ndarray, hi: np.ndarray, ref: np.ndarray,
                  volume_weight: float) -> list[float]:
    """:func:`region_cost` (average squared angle − volume) of every region, from one pass over the samples."""
    dt = ts[1:] - ts[:-1]
    dts = np.append(dt, dt[-1] if dt.size else 1.0)
    w = np.maximum(hi - lo, 1e-12)
    r = ref[:, None]
    msq = _nan_to_zero(((hi - r) ** 3 - (lo - r) ** 3) / (3 * w))
    vol = _nan_to_zero(w * dts[:, None])
    z = np.zeros((1, lo.shape[1]))
    cm = np.concatenate([z, np.cumsum(msq, axis=0)]).tolist()
    cv = np.concatenate([z, np.cumsum(vol, axis=0)]).tolist()
    out = []
    for g in regions:
        j, k0, k1 = g.col, g.k0, g.k1
        out.append((cm[k1][j] - cm[k0][j]) / (k1 - k0) - volume_weight * (cv[k1][j] - cv[k0][j]))
    return out


def _overlap(a: Region, b: Region) -> bool:
    return max(a.lo[-1], b.lo[0]) <= min(a.hi[-1], b.hi[0])


def _staged_dijkstra(by_stage: list[list[int]], succ: list[list[int]], start: list[int], wts: list[float],
                     nr: int):
    """Dijkstra's distances and predecessors from the virtual source (node ``nr``) on the stage graph.

    Edges only go from a stage to the next, so settling the stages in order is Dijkstra's
    own order of finality: each distance is the minimum over its predecessors of their
    distance plus the node's weight, summed in the same order, so the values are those of
    ``scipy.sparse.csgraph.dijkstra``.  The predecessor is that of the strict minimum; where
    two predecessors tie exactly the choice would depend on scipy's heap, so ``None`` is
    returned and the caller asks scipy.  Unreached nodes: inf, predecessor −9999 (scipy's).
    """
    inf = math.inf
    dist = [inf] * (nr + 1)
    pred = [-9999] * (nr + 1)
    dist[nr] = 0.0
    for j in start:
        dist[j] = 0.0 + wts[j]
        pred[j] = nr
    for stage in by_stage:
        for i in stage:
            di = dist[i]
            if di == inf:
                continue
            for j in succ[i]:
                d = di + wts[j]
                dj = dist[j]
                if d < dj:
                    dist[j] = d
                    pred[j] = i
                elif d == dj:
                    return None
    return np.asarray(dist), pred


def choose_path(ts: np.ndarray, lo: np.ndarray, hi: np.ndarray, theta0: float, thetaF: float,
                ref: np.ndarray | None = None, t0: float | None = None, tf: float | None = None,
                buffer0: float = np.radians(5.0), volume_weight: float = 1.0,
                buffer_cap: float = 0.4, force_dijkstra: bool = False) -> RegionPath:
    """Steps 1–4: regions, graph, Dijkstra from θ0 (at the first sample) to θF (at the last), buffer.

    ``ts`` (N,) sample times; ``lo, hi`` (N, M) valid intervals per sample; ``ref`` (N,)
    the angle the cost measures against (zeros: the paper's average squared angle).
    ``t0``/``tf`` span the buffer's half sine (default: the first/last sample).
    When every stage holds a single region the graph is a chain and its only path
    is taken without calling Dijkstra (same answer, less time), and other graphs are
    searched stage by stage (:func:`_staged_dijkstra`), unless ``force_dijkstra``
    (then ``scipy.sparse.csgraph.dijkstra`` always).
    """
    ts = np.asarray(ts, float)
    n = ts.size
    nan = np.empty(n)
    nan.fill(np.nan)
    if n == 0:
        return RegionPath([], [], nan, nan, nan, nan, False, "no samples")
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    if lo.ndim == 2 and lo.shape == hi.shape == (n, 1) and not force_dijkstra:
        one = _single_band(ts, lo[:, 0], hi[:, 0], theta0, thetaF, t0, tf, buffer0, buffer_cap, nan)
        if one is not None:
            return one
    ref = np.zeros(n) if ref is None else np.asarray(ref, float)
    regions = build_regions(lo, hi)
    counts = (~np.isnan(np.asarray(lo, float))).sum(axis=1)
    if (counts == 0).any():
        # a stage with no region (nowhere valid at some sample) breaks every path
        k = int(np.argmax(counts == 0))
        return RegionPath(regions, [], nan, nan, nan, nan, False,
                          f"no valid angle at sample {k} (t = {ts[k]:.3f} s)")
    nr = len(regions)
    n_st = regions[-1].stage + 1
    first = [i for i, r in enumerate(regions) if r.stage == 0]
    start = [i for i in first if regions[i].contains(0, theta0)]
    start_inside = bool(start)
    if not start:
        # the current angle is outside every region: enter the nearest one
        start = [min(first, key=lambda i: regions[i].distance(0, theta0))]
    ends = [i for i, r in enumerate(regions) if r.stage == n_st - 1 and r.contains(n - 1, thetaF)]
    if not ends:
        return RegionPath(regions, [], nan, nan, nan, nan, start_inside,
                          "landing angle outside every final region")
    by_stage: list[list[int]] = [[] for _ in range(n_st)]
    for i, r in enumerate(regions):
        by_stage[r.stage].append(i)
    weights: dict = {}
    if nr == n_st and not force_dijkstra:
        path = list(range(nr))
        if not all(_overlap(regions[i], regions[i + 1]) for i in range(nr - 1)):
            return RegionPath(regions, [], nan, nan, nan, nan, start_inside,
                              "no sequence of overlapping regions reaches the landing angle")
    else:
        costs = np.asarray(_region_costs(regions, ts, np.asarray(lo, float), np.asarray(hi, float), ref,
                                         volume_weight))
        # every path visits one region per stage, so a common shift keeps the best path
        wts = (costs + (1e-6 - min(0.0, float(costs.min())))).tolist()
        # edges go stage s → s + 1; node nr is the virtual source, linked to the start regions
        succ: list[list[int]] = []
        for i in range(nr):
            s = regions[i].stage
            nb = [j for j in by_stage[s + 1] if _overlap(regions[i], regions[j])] if s + 1 < n_st else []
            succ.append(nb)
        staged = None if force_dijkstra else _staged_dijkstra(by_stage, succ, start, wts, nr)
        if staged is not None:
            dist, pred = staged
        else:
            # CSR built directly
            indptr, indices, data = [0], [], []
            for i in range(nr):
                indices.extend(succ[i])
                data.extend(wts[j] for j in succ[i])
                indptr.append(len(indices))
            indices.extend(start)
            data.extend(wts[j] for j in start)
            indptr.append(len(indices))
            g = csr_matrix((np.asarray(data, float), np.asarray(indices, np.int32), np.asarray(indptr, np.int32)),
                           shape=(nr + 1, nr + 1))
            dist, pred = dijkstra(g, directed=True, indices=nr, return_predecessors=True)
        end = min(ends, key=lambda i: dist[i])
        if not np.isfinite(dist[end]):
            return RegionPath(regions, [], nan, nan, nan, nan, start_inside,
                              "no sequence of overlapping regions reaches the landing angle")
        path = []
        i = end
        while i != nr and i >= 0:
            path.append(int(i))
            i = int(pred[i])
        path.reverse()
        weights = {"costs": costs.tolist(), "distance": float(dist[end])}
    if path[0] not in start or path[-1] not in ends:
        return RegionPath(regions, [], nan, nan, nan, nan, start_inside,
                          "no sequence of overlapping regions joins the current and landing angles")
    raw_lo = np.empty(n)
    raw_hi = np.empty(n)
    for i in path:
        r = regions[i]
        raw_lo[r.k0:r.k1] = r.lo
        raw_hi[r.k0:r.k1] = r.hi
    lower, upper = apply_buffer(ts, raw_lo, raw_hi, buffer0,
                                ts[0] if t0 is None else t0, ts[-1] if tf is None else tf, buffer_cap)
    return RegionPath(regions, path, lower, upper, raw_lo, raw_hi, start_inside, weights=weights)


def _single_band(ts, lo, hi, theta0, thetaF, t0, tf, buffer0, cap, nan) -> RegionPath | None:
    """:func:`choose_path` when every sample has one valid interval and no interval jumps.

    That is one stage with one region, the common case: the path is that region (what
    steps 1–4 return, without building the graph).  ``None`` when the case does not apply
    (an empty sample, a jump, a crossed interval): the general steps handle it.
    """
    lk, hk = lo[1:], hi[1:]
    if not ((lo <= hi).all() and not ((lk > hi[:-1]) | (hk < lo[:-1])).any()):      # NaN: not all ≤
        return None
    region = Region(0, 0, ts.size, lo.copy(), hi.copy(), 0)
    start_inside = bool(region.lo[0] <= theta0 <= region.hi[0])
    n = ts.size
    if not region.lo[n - 1] <= thetaF <= region.hi[n - 1]:
        return RegionPath([region], [], nan, nan, nan, nan, start_inside, "landing angle outside every final region")
    raw_lo, raw_hi = lo.copy(), hi.copy()
    lower, upper = apply_buffer(ts, raw_lo, raw_hi, buffer0, ts[0] if t0 is None else t0,
                                ts[-1] if tf is None else tf, cap)
    return RegionPath([region], [0], lower, upper, raw_lo, raw_hi, start_inside)


def apply_buffer(ts, lower, upper, buffer0: float, t0: float, tf: float, cap: float = 0.4):
    """Eq. 29: lower + θ⁰ sin(π (t − t0)/(tf − t0)), upper − the same; at most ``cap`` of the width each."""
    ts = np.asarray(ts, float)
    span = max(tf - t0, 1e-9)
    # np.clip(x, 0, 1) as maximum-then-minimum: the same values, a third of the call cost
    b = buffer0 * np.sin(np.pi * np.minimum(np.maximum((ts - t0) / span, 0.0), 1.0))
    b = np.minimum(b, cap * np.maximum(upper - lower, 0.0))
    return lower + b, upper - b
