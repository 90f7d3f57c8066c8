"""eval-gp scores what the service would publish: same conditioning samples, same forecasts."""
from __future__ import annotations

import numpy as np
import pytest

from services.prediction.evaluate import conditioning_sets, evaluate
from services.prediction.scheduler import ForecastScheduler, SchedulerParams
from services.prediction.synth import synthetic_swings


def test_conditioning_sets_match_the_service(model):
    t, a, h = synthetic_swings(1, 31, rate_hz=1000)[0]
    keep = ~((t > 0.15) & (t < 0.19))                      # a pose gap
    t, a, h = t[keep], a[keep], h[keep]
    sched = ForecastScheduler(model, SchedulerParams(), lambda prev: 0.45)
    sched.event("heel_strike", 9.3, 0)
    sched.event("toe_off", 10.0, 1)
    outs = [o for o in (sched.pose(10.0 + ti, ai, hi) for ti, ai, hi in zip(t, a, h)) if o is not None]
    sets = list(conditioning_sets(t))
    assert len(outs) == len(sets) > 30
    for o, sel in zip(outs, sets):
        np.testing.assert_allclose(o.cond_t_s, t[sel], atol=1e-9)
        np.testing.assert_array_equal(o.cond_thigh_rad, a[sel])


def test_hold_and_counts_by_hand(model):
    swings = synthetic_swings(2, 32, rate_hz=500)
    rep = evaluate(model, swings, (0.1,))
    # the hold baseline, computed independently
    se, n = 0.0, 0
    for t, a, _ in swings:
        for sel in conditioning_sets(t):
            now = t[sel[-1]]
            if now + 0.1 <= t[-1] + 1e-12:
                se += (a[sel[-1]] - np.interp(now + 0.1, t, a)) ** 2
                n += 1
    r = rep["groups"]["all"]["thigh_angle_deg"]["100"]
    assert r["n"] == n
    assert r["hold"] == pytest.approx(np.degrees(np.sqrt(se / n)), rel=1e-12)
    assert set(rep["groups"]) == {"all"}
