"""The planner cycle returns what the recorded planner returned, within what piqp guarantees — on every
piqp build this CPU can load (issue 21: green on every machine, not only on the recording's).

``data/plan_cycles.npz`` holds seeded closed-loop cycles of both modes
(:mod:`tests.planning.plan_fixture`).  Each case is replayed once per piqp build (``plain``,
``avx2``, ``avx512``: each imported explicitly with :func:`services.common.qp.use_piqp_build`),
and :func:`tests.planning.plan_check.check_case` compares it with the recording: each QP against
piqp's own optimality conditions, the discrete outcomes exactly (but at the named ties of
:data:`~tests.planning.plan_check.TIES`), the plans, IK bounds and clearances within the distance
that piqp's tolerances allow between two accepted solves (derived in
:mod:`tests.planning.qp_tolerance`).

Why not 1e-9, as before: an interior-point solve's result depends on every rounding on the way, so
any change of bits in the problem data (numpy's SIMD paths differ between CPUs) or in the solver
(piqp's builds) moves the solution anywhere within the solver's tolerance — up to ~1e-2 rad on the
soft problems, whose 1e6 penalty loosens the relative tests.  On this repository's recording
machine the ``plain`` build differs from the recording by up to 1.9e-2 rad on soft cycles and
6.8e-5 rad on ok ones, and turns one accepted solve into an iteration-limit failure (the named tie);
the ``avx2`` build reproduces it bit for bit.
"""
import numpy as np
import pytest

import services.planning.spline_qp as spline_qp
from services.common import qp
from services.planning.planner import SwingPlanner
from tests.planning.plan_check import TIES, check_case
from tests.planning.plan_fixture import CASES, STATUS, expected, load, replay, replay_cases
from tests.planning.qp_tolerance import Capture, at_tie

INDEX, ARRAYS = load()
LOADABLE = [b for b in qp.PIQP_BUILDS if qp.piqp_build_loads(b)]


@pytest.fixture(params=LOADABLE)
def piqp_build(request):
    """Every solve of the test with one piqp build, imported explicitly; piqp's own choice after."""
    qp.use_piqp_build(request.param)
    assert qp.piqp_build() == request.param
    yield request.param
    qp.use_piqp_build(None)


def test_the_builds_under_test_include_the_plain_one_and_piqps_choice():
    import piqp
    import piqp.instruction_set as isa
    assert "plain" in LOADABLE
    chosen = "avx512" if isa.avx512f and "avx512" in LOADABLE else "avx2" if isa.avx2 else "plain"
    assert chosen in LOADABLE, f"piqp picks {chosen} on this CPU, and it does not load"
    assert piqp.DenseSolver.__module__.endswith(qp.PIQP_BUILDS[chosen])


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
def test_replayed_cycles_agree_within_what_piqp_guarantees(piqp_build, name):
    fails = check_case(INDEX, ARRAYS, name)
    assert not fails, f"{len(fails)} disagreements under piqp {piqp_build}, first: " + "; ".join(fails[:5])


@pytest.mark.parametrize("tie", sorted(TIES))
def test_each_named_tie_is_at_piqps_threshold(piqp_build, tie):
    """A named tie is no blanket excuse: on every build, some solve of that cycle is within the tie band."""
    name, cycle = tie
    sp = replay(INDEX[name]["setup"])
    assert isinstance(sp, SwingPlanner)
    cap = Capture(sp._pool)
    for item in replay_cases(INDEX, ARRAYS, name, forced=True, planner=sp):
        c, _, _ = item
        solves = cap.take()
        if c == cycle:
            assert any(at_tie(s) for s in solves), [(s.status, s.iterations, s.ratios()) for s in solves]
            return
    pytest.fail(f"{name} has no cycle {cycle}")


def _without_rows(cls):
    rows = cls.rows

    def none(self, b):
        r = rows(self, b)
        return spline_qp.Constraint(r.G[:0], r.lo[:0], r.hi[:0], r.soft, r.penalty, r.penalty_l1)
    return none


# a constraint dropped from the QP, and recorded cases where it is active
DROPPED = {"VelocityLimits": ("alt_drop9", "joint_c61cade_drop6"),       # eqs. 37–38
           "HeelFirst": ("joint_drop9",),                                 # the heel-first landing row
           "AngleBounds": ("alt_nodrop", "joint_c61cade_drop6")}          # eqs. 35–36


@pytest.mark.parametrize("constraint", sorted(DROPPED))
def test_a_dropped_constraint_fails_the_equivalence(piqp_build, constraint, monkeypatch):
    """The tolerances are not so loose that a real change to the planner passes."""
    monkeypatch.setattr(getattr(spline_qp, constraint), "rows", _without_rows(getattr(spline_qp, constraint)))
    for name in DROPPED[constraint]:
        fails = check_case(INDEX, ARRAYS, name)
        assert fails, f"{name} agrees with the recording without {constraint} under piqp {piqp_build}"


def test_the_replay_is_forced_with_the_recorded_plans():
    """Forcing hands each cycle the recorded plan of the cycle before: on a planner whose solves all
    fail, every cycle still starts from the recording (it returns the recorded plans, reused)."""
    name = "alt_drop5"
    sp = replay(INDEX[name]["setup"])
    sp._pool.solve = lambda prob: qp.Solution(None, "refused by the test")
    want = expected(INDEX, ARRAYS, name)
    for item in replay_cases(INDEX, ARRAYS, name, forced=True, planner=sp):
        c, got, rec = item
        if c == 0:
            continue
        assert STATUS[int(got["scalars"][0])] == "reused"
        prev = want[c - 1]["knee"]
        assert np.array_equal(got["knee"], prev), f"cycle {c}: not the recorded plan of cycle {c - 1}"
        if c > 5:
            break


def test_the_divergence_finder_names_the_stage_that_changed(monkeypatch):
    """``plan_diverge`` (how the cause of a disagreement is found on a new machine) names the first stage
    whose bits change: recorded here on the fly, then replayed with one stage nudged by an ulp."""
    import tests.planning.plan_diverge as pd
    import tests.planning.plan_fixture as pf
    name = "alt_drop5"
    here = {name: pd.stages(INDEX, ARRAYS, name)}
    assert pd.first_divergence(INDEX, ARRAYS, name, here) is None

    kwargs = pf.plan_kwargs
    def nudged_inputs(arr, cyc, opt):
        kw = kwargs(arr, cyc, opt)
        if cyc["i"] == 50:
            kw["height_mean"] = np.nextafter(kw["height_mean"], 2.0)
        return kw
    with monkeypatch.context() as m:
        m.setattr(pf, "plan_kwargs", nudged_inputs)
        m.setattr(pd, "plan_kwargs", nudged_inputs)
        assert pd.first_divergence(INDEX, ARRAYS, name, here) == (5, "inputs")

    stack = spline_qp.stack
    def nudged_qp(*a, **k):
        p = stack(*a, **k)
        p.c = np.nextafter(p.c, np.inf)
        return p
    with monkeypatch.context() as m:
        m.setattr("services.planning.planner.stack", nudged_qp)
        c, stage = pd.first_divergence(INDEX, ARRAYS, name, here)
        assert (c, stage) == (0, "qp data")

    if len(LOADABLE) >= 2:              # two builds: their first difference is piqp's own arithmetic
        a, b = LOADABLE[:2]
        qp.use_piqp_build(a)
        try:
            rec = {name: pd.stages(INDEX, ARRAYS, name)}
            qp.use_piqp_build(b)
            d = pd.first_divergence(INDEX, ARRAYS, name, rec)
        finally:
            qp.use_piqp_build(None)
        assert d is None or d[1] == "qp solve", f"piqp {a} against {b}: {d}"
