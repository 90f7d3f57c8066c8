"""The planner cycle returns what the recorded planner returned (issue 6: faster, same results).

``data/plan_cycles.npz`` holds seeded closed-loop cycles of both modes recorded with the
planner before its speed work (see :mod:`tests.planning.plan_fixture`): each cycle is
replayed on a fresh planner built from the recorded parameters, and the plan (both
joints' knots and τ-coefficients, eqs. 30–33), the status, QP count, predicted
clearance, SQP violation and the ``plan/bounds`` data (IK roots eqs. 27–28, intervals,
regions, path and buffered bounds eq. 29) must agree with the recording to 1e-9.

The outputs were re-recorded on the same inputs for issue 17's exact-penalty soft rows
(:func:`~tests.planning.plan_fixture.rerecord`); agreement to 1e-9 holds for one piqp build
(these solves differ by up to ~1e-4 between piqp's avx2 and avx512 builds).
"""
import numpy as np
import pytest

from services.planning.planner import SwingPlanner
from tests.planning.plan_fixture import CASES, STATUS, expected, load, replay_cases

TOL = 1e-9
INDEX, ARRAYS = load()


def _close(name, c, key, got, want):
    got = np.asarray(got, float)
    assert got.shape == want.shape, f"{name} cycle {c} {key}: shape {got.shape} != recorded {want.shape}"
    nan_g, nan_w = np.isnan(got), np.isnan(want)
    assert np.array_equal(nan_g, nan_w), f"{name} cycle {c} {key}: NaN pattern differs"
    ok = ~nan_w
    inf_w = np.isinf(want) & ok
    assert np.array_equal(got[inf_w], want[inf_w]), f"{name} cycle {c} {key}: inf differs"
    fin = ok & ~inf_w
    err = float(np.max(np.abs(got[fin] - want[fin]), initial=0.0))
    assert err <= TOL, f"{name} cycle {c} {key}: differs from the recording by {err:.3g}"


def test_fixture_covers_both_modes_and_every_status():
    modes = {INDEX[n]["setup"]["params"]["mode"] for n in INDEX}
    assert modes == {"alternating", "joint"}
    seen = set()
    for n in INDEX:
        for v in expected(INDEX, ARRAYS, n).values():
            seen.add(STATUS[int(v["scalars"][0])])
    assert seen == set(STATUS)
    assert set(INDEX) == set(CASES)


@pytest.mark.parametrize("name", sorted(INDEX))
def test_replayed_cycles_match_the_recording(name):
    *cycles, sp = replay_cases(INDEX, ARRAYS, name)
    assert isinstance(sp, SwingPlanner)
    for c, got, rec in cycles:
        assert sorted(got) == sorted(rec), f"{name} cycle {c}: recorded fields {sorted(rec)}, got {sorted(got)}"
        g, w = got["scalars"], rec["scalars"]
        assert STATUS[int(g[0])] == STATUS[int(w[0])], f"{name} cycle {c}: status"
        assert int(g[1]) == int(w[1]), f"{name} cycle {c}: QPs {int(g[1])} != recorded {int(w[1])}"
        for key in sorted(rec):
            _close(name, c, key, got[key], rec[key])
    assert len(cycles) == len(expected(INDEX, ARRAYS, name))
    assert {"qp_failures": sp.qp_failures, "soft_count": sp.soft_count, "cycles": sp.cycles} == INDEX[name]["end"]
