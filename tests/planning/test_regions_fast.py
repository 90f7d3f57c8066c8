"""choose_path's shortcuts (Fig. 4, eq. 29) return what scipy's Dijkstra over the region graph returns."""
import numpy as np
import pytest

import services.planning.regions as regions
from services.planning.regions import choose_path


def _same(a, b):
    assert a.path == b.path and a.reason == b.reason and a.start_inside == b.start_inside
    if a.weights and b.weights:             # the chain shortcut records none
        assert a.weights == b.weights
    assert len(a.regions) == len(b.regions)
    for x, y in ((a.lower, b.lower), (a.upper, b.upper), (a.raw_lower, b.raw_lower), (a.raw_upper, b.raw_upper)):
        assert np.array_equal(x, y, equal_nan=True)


def _bands(rng, n, m):
    """Piecewise-constant interval counts (≤ m per sample), bands drifting, now and then a jump."""
    lo = np.full((n, m), np.nan)
    hi = np.full((n, m), np.nan)
    cnt = np.repeat(rng.integers(1, m + 1, 4), int(np.ceil(n / 4)))[:n]
    base = np.cumsum(rng.normal(0, 0.03, (n, m)), axis=0) + np.arange(m) * 0.5
    for k in range(n):
        c = cnt[k]
        lo[k, :c] = np.sort(base[k, :c])
        hi[k, :c] = lo[k, :c] + rng.uniform(0.05, 0.3, c)
    if rng.random() < 0.2:
        lo[n // 2, 0] += 0.4
        hi[n // 2, 0] += 0.4
    return lo, hi


@pytest.mark.parametrize("seed", range(6))
def test_staged_shortest_path_is_scipys_dijkstra(seed):
    rng = np.random.default_rng(seed)
    graphs = 0
    for _ in range(150):
        n = int(rng.integers(2, 25))
        ts = np.sort(rng.uniform(0, 0.4, n)) + np.arange(n) * 1e-3
        lo, hi = _bands(rng, n, int(rng.integers(2, 4)))
        th0 = float(lo[0, 0] + rng.uniform(-0.05, 0.3))
        thF = float(np.nanmean(lo[-1]) + rng.uniform(-0.1, 0.2))
        ref = rng.normal(size=n) * 0.3
        a = choose_path(ts, lo, hi, th0, thF, ref, buffer0=0.08)
        b = choose_path(ts, lo, hi, th0, thF, ref, buffer0=0.08, force_dijkstra=True)
        _same(a, b)
        graphs += "distance" in b.weights and a.ok
    assert graphs >= 10                     # real multi-region graphs were solved


@pytest.mark.parametrize("seed", range(4))
def test_single_band_shortcut_is_the_four_steps(seed):
    rng = np.random.default_rng(10 + seed)
    for trial in range(200):
        n = int(rng.integers(1, 25))
        ts = np.sort(rng.uniform(0, 0.4, n)) + np.arange(n) * 1e-3
        base = np.cumsum(rng.normal(0, 0.05, n))
        lo = (base + rng.uniform(-0.1, 0, n))[:, None]
        hi = (base + rng.uniform(0, 0.2, n))[:, None]
        if trial % 5 == 0:
            k = rng.integers(n)
            lo[k] += 1.0                       # a jump: two stages
            hi[k] += 1.0
        th0, thF = float(base[0] + rng.normal(0, 0.05)), float(base[-1] + rng.normal(0, 0.05))
        _same(choose_path(ts, lo, hi, th0, thF, buffer0=0.08, t0=0.0, tf=0.45),
              choose_path(ts, lo, hi, th0, thF, buffer0=0.08, t0=0.0, tf=0.45, force_dijkstra=True))


def test_exact_tie_between_predecessors_is_left_to_scipy(monkeypatch):
    # two identical first-stage regions both hold the start angle and both feed one region
    ts = np.linspace(0.01, 0.2, 10)
    lo = np.full((10, 2), np.nan)
    hi = np.full((10, 2), np.nan)
    lo[:5] = [0.0, 0.0]
    hi[:5] = [0.5, 0.5]
    lo[5:, 0], hi[5:, 0] = 0.1, 0.4
    calls = []
    real = regions.dijkstra
    monkeypatch.setattr(regions, "dijkstra", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert regions._staged_dijkstra([[0, 1], [2]], [[2], [2], []], [0, 1], [1.0, 1.0, 2.0], 3) is None
    a = choose_path(ts, lo, hi, 0.2, 0.2)
    assert calls, "the tie went to scipy"
    _same(a, choose_path(ts, lo, hi, 0.2, 0.2, force_dijkstra=True))
    assert a.ok
