"""Recorded planner cycles: inputs and outputs of :meth:`SwingPlanner.plan` over seeded swings.

``python -m tests.planning.plan_fixture`` (re)writes ``data/plan_cycles.npz`` with the
planner as it is now.  It was first written by the planner *before* the speed work of
issue 6 (commit 88962f2), so :mod:`tests.planning.test_plan_equivalence` checks that the
faster cycle returns the same plans (spline coefficients to 1e-9), statuses, QP counts,
clearances and ``plan/bounds`` data.  Regenerate it only when the planner's *results*
are meant to change (a new default or algorithm), and say so in the commit.
The ``*_c61cade_*`` cases were added later with the then-new defaults (clearance ramp,
1.5 cm alternating clearance), recorded by a reference copy of the package: the planner
logic of c61cade on the modules of 88962f2 (``--ref``), i.e. again without the speed work.
Issue 17 re-recorded the outputs on the same inputs (``--rerecord NOTE``) for the exact-penalty soft
rows; ``--compare NPZ`` prints how the planner now differs from any recorded file.

Every case records what it needs to be replayed without its closed-loop driver: the
planner, leg, minimum-jerk and joint-limit parameters, the 1 kHz swing arrays the
forecasts are cut from (:func:`plan_kwargs` cuts them, for recording and replay alike),
and per cycle the sample index, swing time and joint states handed to ``plan`` (those
come from the previous recorded plan, so a replay that returned a different plan would
show it at once).  The driver runs the closed loop of
:func:`services.planning.scenarios.follow` (joints on the plan, 100 Hz), with the node's
extras: a GP-prior stand-in (the no-drop hip) with the measured hip rate, optional
PD-like lag of the measured joints (now and then beyond the 10° re-seed), 2- and
3-element states, jittered cycle times, and swings back to back on one planner.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from services.common.leg_model import LegParams
from services.planning.minjerk import MinJerkParams, MinJerkPlanner
from services.planning.planner import PlannerParams, SwingPlanner
from services.common.safety import JointLimits
from services.planning.spline import PiecewiseQuintic
from services.planning.scenarios import (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, TOE_OFF_KNEE, TOE_OFF_KNEE_VEL,
                                         synthetic_swing)

PATH = Path(__file__).with_name("data") / "plan_cycles.npz"
D = math.radians

# name: (planner params overrides, swings [(drop_m, onset, len, duration, thigh_scale)], driver options)
CASES: dict = {
    "alt_nodrop": ({}, [(0.0, 0.05, 0.25, 0.40, 1.0)], {}),
    "alt_drop5": ({}, [(0.05, 0.05, 0.25, 0.40, 1.0)], {}),
    "alt_drop9": ({}, [(0.09, 0.03, 0.25, 0.42, 1.05)], {}),
    "alt_drop4_nominal": ({}, [(0.04, 0.06, 0.2, 0.38, 1.0)], {"forecast": "nominal"}),
    "alt_drop6_offset": ({}, [(0.06, 0.04, 0.2, 0.40, 0.95)], {"forecast": "offset", "step": 5}),
    "alt_lag_3state": ({}, [(0.03, 0.05, 0.25, 0.40, 1.0)], {"lag": True, "state3": True, "jitter": True}),
    "alt_measured_lag": ({"initial_state": "measured"}, [(0.02, 0.05, 0.25, 0.40, 1.0)], {"lag": True}),
    "alt_paper": ({"initial_state": "measured", "hip_persistence": False, "drop_extrapolation_s": 0.0,
                   "heel_first_frac": 0.0, "alternating_clearance_m": 0.0},
                  [(0.05, 0.05, 0.25, 0.40, 1.0)], {"prior": False}),
    "alt_unc_zero_ref": ({"uncertainty_margin": "on", "angle_reference": "zero"},
                         [(0.04, 0.05, 0.25, 0.40, 1.0)], {}),
    "alt_n12_no_bounds": ({"n_samples": 12}, [(0.05, 0.08, 0.2, 0.37, 1.0)], {"with_bounds": False}),
    "alt_nosoft_drop9": ({"soft_fallback": False}, [(0.09, 0.02, 0.3, 0.40, 1.1)], {}),
    "alt_two_swings": ({}, [(0.0, 0.05, 0.25, 0.40, 1.0), (0.07, 0.05, 0.2, 0.43, 1.05)], {"no_reset": True}),
    "joint_nodrop": ({"mode": "joint"}, [(0.0, 0.05, 0.25, 0.40, 1.0)], {}),
    "joint_drop5": ({"mode": "joint"}, [(0.05, 0.05, 0.25, 0.40, 1.0)], {}),
    "joint_drop9": ({"mode": "joint"}, [(0.09, 0.03, 0.25, 0.42, 1.05)], {}),
    "joint_drop4_nominal": ({"mode": "joint"}, [(0.04, 0.06, 0.2, 0.38, 1.0)], {"forecast": "nominal"}),
    "joint_lag_jitter": ({"mode": "joint"}, [(0.03, 0.05, 0.25, 0.40, 1.0)],
                         {"lag": True, "state3": True, "jitter": True, "forecast": "offset"}),
    "joint_nounc_zero_ref": ({"mode": "joint", "uncertainty_margin": "off", "angle_reference": "zero"},
                             [(0.05, 0.05, 0.25, 0.40, 1.0)], {}),
    "joint_paper_n30": ({"mode": "joint", "initial_state": "measured", "hip_persistence": False,
                         "heel_first_frac": 0.0, "n_samples": 30, "sqp_iters": 2},
                        [(0.06, 0.05, 0.25, 0.40, 1.0)], {"prior": False, "with_bounds": False}),
    "joint_two_swings": ({"mode": "joint"}, [(0.02, 0.05, 0.25, 0.41, 1.0), (0.08, 0.04, 0.2, 0.39, 0.95)],
                         {"no_reset": True}),
}

STATUS = ("ok", "reused", "soft")


def _bench_like(rng: np.random.Generator):
    return (float(rng.uniform(0.0, 0.09)), float(rng.uniform(0.02, 0.12)), float(rng.uniform(0.15, 0.3)),
            float(rng.uniform(0.36, 0.44)), float(rng.uniform(0.9, 1.1)))


# two more cases drawn as the bench draws its swings (seed 11)
_rng = np.random.default_rng(11)
CASES["alt_bench_seed11"] = ({}, [_bench_like(_rng) for _ in range(2)], {})
CASES["joint_bench_seed11"] = ({"mode": "joint"}, [_bench_like(_rng) for _ in range(2)], {})


# Parameters added after the recording, at the value that reproduces the recorded planner.
_NEUTRAL = {"clearance_ramp_s": 0.0}

# Cases recorded later, with the defaults of the planner logic at c61cade (clearance ramp 30 ms,
# 1.5 cm alternating clearance) run on the pre-speed-work modules of 88962f2
# (``python -m tests.planning.plan_fixture --ref DIR --only c61cade``; see :func:`record`).
_rng = np.random.default_rng(29)
CASES_C61CADE: dict = {
    "alt_c61cade_nodrop": ({}, [(0.0, 0.05, 0.25, 0.40, 1.0)], {}),
    "alt_c61cade_drop6": ({}, [(0.06, 0.04, 0.22, 0.40, 1.0)], {}),
    "alt_c61cade_bench": ({}, [_bench_like(_rng) for _ in range(3)], {"lag": True}),
    "joint_c61cade_drop6": ({"mode": "joint"}, [(0.06, 0.04, 0.22, 0.40, 1.0)], {}),
    "joint_c61cade_bench": ({"mode": "joint"}, [_bench_like(_rng) for _ in range(3)], {"jitter": True}),
}
CASES.update(CASES_C61CADE)


def _planner(pp: dict, leg: dict, mj: dict, lim: list) -> SwingPlanner:
    return SwingPlanner(LegParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in leg.items()}),
                        PlannerParams(**{**_NEUTRAL, **pp}), MinJerkPlanner(MinJerkParams(**mj)),
                        (JointLimits(*lim[0]), JointLimits(*lim[1])))



BOUNDS_EVERY = 3      # plan/bounds data recorded on every third cycle (the plans on all)


def outputs(res, t: float, with_bounds_data: bool) -> dict:
    """The result fields compared by the equivalence test (timings excluded)."""
    out = {
        "knee": np.concatenate([res.knee.knots, res.knee.coeffs.ravel()]),
        "ankle": np.concatenate([res.ankle.knots, res.ankle.coeffs.ravel()]),
        "scalars": np.array([STATUS.index(res.status), res.n_qp, res.clearance_min_m,
                             float(res.detail.get("sqp_violation_m", np.nan)),
                             float(res.bounds_msg(t, 0) is not None)]),
        "sample_s": res.sample_s,
    }
    if not with_bounds_data:
        return out
    for j in ("knee", "ankle"):
        jb = getattr(res, f"{j}_bounds")
        if jb is None:
            continue
        b = jb.bounds
        out[f"{j}_applied"] = np.stack([jb.lower, jb.upper])
        out[f"{j}_roots"] = np.stack([b.toe.lower, b.toe.upper, b.heel.lower, b.heel.upper, b.ground * 1.0])
        out[f"{j}_intervals"] = np.stack([b.intervals_lo, b.intervals_hi])
        if jb.path is not None:
            p = jb.path
            out[f"{j}_regions"] = np.array([[r.stage, r.k0, r.k1, r.col] for r in p.regions], float).reshape(-1, 4)
            out[f"{j}_path"] = np.array(p.path, float)
            out[f"{j}_path_raw"] = np.stack([p.raw_lower, p.raw_upper])
    return out


def swing_arrays(spec, leg: LegParams) -> dict:
    """The 1 kHz swing (and its no-drop twin, the GP-prior stand-in) a case's forecasts are cut from."""
    sw = synthetic_swing(*spec[:3], duration_s=spec[3], thigh_scale=spec[4], leg=leg)
    nominal = synthetic_swing(0.0, duration_s=spec[3], thigh_scale=spec[4], leg=leg)
    return {"t": sw.t, "thigh": sw.thigh, "hip": sw.hip, "nominal": nominal.hip,
            "rate": np.gradient(sw.hip, sw.t), "duration": np.array(sw.duration_s)}


def plan_kwargs(arr: dict, cyc: dict, opt: dict) -> dict:
    """``plan``'s arguments at one cycle: the forecast cut from the swing at sample ``i``."""
    i, t, step = cyc["i"], cyc["t"], opt.get("step", 10)
    ft = arr["t"][i::step].copy()
    ft[0] = t
    kind = opt.get("forecast", "oracle")
    if kind == "oracle":
        hip = arr["hip"][i::step]
    elif kind == "nominal":
        hip = arr["nominal"][i::step]
    else:
        hip = arr["nominal"][i::step] + (arr["hip"][i] - arr["nominal"][i])
    kw = {"swing_time_s": t, "swing_duration_s": float(arr["duration"]), "knee_state": tuple(cyc["knee_state"]),
          "ankle_state": tuple(cyc["ankle_state"]), "forecast_times": ft, "thigh_mean": arr["thigh"][i::step].copy(),
          "thigh_std": np.full(ft.size, D(2.0)) * (1 + 0.5 * (ft - t)), "height_mean": np.array(hip, float),
          "height_std": 0.002 + 0.02 * (ft - t), "with_bounds": opt.get("with_bounds", True)}
    if opt.get("prior", True):
        kw["height_prior"] = arr["nominal"][i::step].copy()
        kw["height_rate"] = float(arr["rate"][i])
    return kw


def _setup(name: str) -> dict:
    over = CASES[name][0]
    sp0 = SwingPlanner()
    return {"params": dataclasses.asdict(PlannerParams(**over)), "leg": dataclasses.asdict(LegParams()),
            "minjerk": dataclasses.asdict(MinJerkParams()),
            "limits": [dataclasses.astuple(sp0.knee_lim), dataclasses.astuple(sp0.ankle_lim)]}


def replay(setup: dict) -> SwingPlanner:
    return _planner(setup["params"], setup["leg"], setup["minjerk"], setup["limits"])


RECORDED_WITH = "services.planning as it is"
START_KNEE = (TOE_OFF_KNEE, TOE_OFF_KNEE_VEL, 0.0)
START_ANKLE = (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, 0.0)


def record(path: Path = PATH, names=None, merge: bool = False) -> dict:
    """Run the cases (all, or ``names``) closed loop with the planner as it is now and write the
    fixture; ``merge`` keeps the other cases already in the file."""
    arrays: dict = {}
    index: dict = {}
    if merge and path.exists():
        index, arrays = load(path)
        arrays = dict(arrays)
    for name, (_, swings, opt) in CASES.items():
        if names is not None and name not in names:
            continue
        for k in [k for k in arrays if k.startswith(name + "/")]:
            del arrays[k]
        setup = _setup(name)
        sp = replay(setup)
        rng = np.random.default_rng(sum(map(ord, name)))   # a seed per case, stable across runs
        entry = {"setup": setup, "opt": opt, "swings": [], "recorded_with": RECORDED_WITH}
        outs: dict = {}
        c = 0
        for si, spec in enumerate(swings):
            arr = swing_arrays(spec, sp.leg)
            for k, v in arr.items():
                arrays[f"{name}/swing{si}/{k}"] = v
            reset = si == 0 or not opt.get("no_reset")
            if reset:
                sp.reset()
                sp.start_swing(float(arr["duration"]), START_KNEE, START_ANKLE)
            knee_s, ankle_s = sp.knee, sp.ankle
            cycles = []
            for i in range(0, int(round(float(arr["duration"]) * 1000)), 10):
                t = float(arr["t"][i]) + (float(rng.uniform(-3e-4, 3e-4)) if opt.get("jitter") and i else 0.0)
                nd = 3 if opt.get("state3") and (i // 10) % 2 else 2
                ks, as_ = knee_s.state(t)[:nd], ankle_s.state(t)[:nd]
                if opt.get("lag") and i:
                    # a PD drive behind its command; beyond planner.reseed (10°) now and then
                    ks = (ks[0] - D(float(rng.uniform(0, 14))), ks[1] - D(float(rng.uniform(0, 60)))) + tuple(ks[2:])
                    as_ = (as_[0] + D(float(rng.uniform(-3, 3))), as_[1]) + tuple(as_[2:])
                cyc = {"i": i, "t": t, "knee_state": [float(v) for v in ks], "ankle_state": [float(v) for v in as_],
                       "bounds": c % BOUNDS_EVERY == 0}
                kw = plan_kwargs(arr, cyc, opt)
                res = sp.plan(**kw)
                for k, v in outputs(res, t, cyc["bounds"]).items():
                    outs.setdefault(k, {})[c] = np.asarray(v, float)
                cycles.append(cyc)
                knee_s, ankle_s = res.knee, res.ankle
                c += 1
            entry["swings"].append({"reset": reset, "cycles": cycles})
        entry["end"] = {"qp_failures": sp.qp_failures, "soft_count": sp.soft_count, "cycles": sp.cycles}
        # one flat array per output key; shapes per cycle in the index
        entry["outputs"] = {}
        for k, per in outs.items():
            entry["outputs"][k] = {str(ci): list(a.shape) for ci, a in per.items()}
            arrays[f"{name}/out/{k}"] = np.concatenate([a.ravel() for a in per.values()])
        index[name] = entry
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays["index"] = np.array(json.dumps(index))
    np.savez_compressed(path, **arrays)
    return index


def load(path: Path = PATH):
    """(index, arrays) of the fixture; ``expected(index, arrays, case)`` unpacks the outputs."""
    z = np.load(path)
    return json.loads(str(z["index"])), {k: z[k] for k in z.files if k != "index"}


def expected(index: dict, arrays: dict, name: str) -> dict:
    """{cycle: {key: array}} of one case, as recorded."""
    out: dict = {}
    for k, shapes in index[name]["outputs"].items():
        flat = arrays[f"{name}/out/{k}"]
        o = 0
        for ci, shp in shapes.items():
            n = int(np.prod(shp)) if shp else 1
            out.setdefault(int(ci), {})[k] = flat[o:o + n].reshape(shp)
            o += n
    return out


def recorded_plan(out: dict, joint: str) -> PiecewiseQuintic:
    """A joint's plan as recorded in a cycle's outputs (knots, then the τ-coefficients; eqs. 30–33)."""
    v = np.asarray(out[joint], float)
    n = (v.size - 1) // 7
    return PiecewiseQuintic(v[:n + 1], v[n + 1:].reshape(n, 6))


def replay_cases(index: dict, arrays: dict, name: str, forced: bool = False, planner=None):
    """Replay one recorded case on a fresh planner: yields (cycle, outputs now, outputs recorded), then the
    planner (its counters) as the last item.

    ``forced``: before each cycle the plans the planner carries (the plan in force, the C² start of the
    next QP) are set to the *recorded* ones of the cycle before, so that every cycle sees the recorded
    inputs and nothing of the replay's own earlier solves: a difference within the solver's tolerance
    then stays in its cycle instead of travelling down the swing.  ``planner``: replay on this one."""
    entry = index[name]
    want = expected(index, arrays, name)
    sp = planner if planner is not None else replay(entry["setup"])
    c = 0
    for si, swing in enumerate(entry["swings"]):
        arr = {k: arrays[f"{name}/swing{si}/{k}"] for k in ("t", "thigh", "hip", "nominal", "rate", "duration")}
        if swing["reset"]:
            sp.reset()
            sp.start_swing(float(arr["duration"]), START_KNEE, START_ANKLE)
        for k, cyc in enumerate(swing["cycles"]):
            if forced and (k or not swing["reset"]) and c:
                sp.knee, sp.ankle = recorded_plan(want[c - 1], "knee"), recorded_plan(want[c - 1], "ankle")
            res = sp.plan(**plan_kwargs(arr, cyc, entry["opt"]))
            yield c, outputs(res, cyc["t"], cyc["bounds"]), want[c]
            c += 1
    yield sp


def largest_difference(got: dict, rec: dict) -> tuple[float, str]:
    """The largest absolute difference over the compared fields (scalars: clearance and SQP violation),
    inf where shapes or NaN/inf patterns differ, and the field it is in."""
    worst, where = 0.0, ""
    for key in sorted(rec):
        g, w = np.asarray(got.get(key, np.zeros(0)), float), rec[key]
        if key == "scalars":
            g, w = g[2:4], w[2:4]
        if g.shape != w.shape or not np.array_equal(np.isfinite(g), np.isfinite(w)) \
                or not np.array_equal(g[np.isinf(w)], w[np.isinf(w)]):
            return math.inf, key
        fin = np.isfinite(w)
        e = float(np.max(np.abs(g[fin] - w[fin]), initial=0.0))
        if e > worst:
            worst, where = e, key
    return worst, where


def compare(path: Path) -> dict:
    """Replay the fixture at ``path`` with the planner as it is: per case the cycles that differ by more
    than 1e-9, the largest difference, status and QP-count changes (for a closing note)."""
    index, arrays = load(path)
    out = {}
    for name in sorted(index):
        *cycles, _ = replay_cases(index, arrays, name)
        row = {"cycles": len(cycles), "differ": 0, "max": 0.0, "status": {}, "qps": [0, 0]}
        for _, got, rec in cycles:
            e, _ = largest_difference(got, rec)
            row["differ"] += e > 1e-9
            row["max"] = max(row["max"], e)
            tr = f"{STATUS[int(rec['scalars'][0])]}->{STATUS[int(got['scalars'][0])]}"
            row["status"][tr] = row["status"].get(tr, 0) + 1
            row["qps"][0] += int(rec["scalars"][1])
            row["qps"][1] += int(got["scalars"][1])
        out[name] = row
    return out


def rerecord(path: Path = PATH, note: str = "") -> dict:
    """Keep every case's recorded inputs (setups, swing arrays, per-cycle times and joint states) and
    write the outputs of the planner as it is now: for a change of the planner's results that is meant
    (say which in ``note`` and in the commit), without re-running the closed loops that drew the inputs."""
    index, arrays = load(path)
    arrays = dict(arrays)
    for name in index:
        *cycles, sp = replay_cases(index, arrays, name)
        entry = index[name]
        entry["outputs"] = {}
        outs: dict = {}
        for c, got, _ in cycles:
            for k, v in got.items():
                outs.setdefault(k, {})[c] = np.asarray(v, float)
        for k, per in outs.items():
            entry["outputs"][k] = {str(ci): list(a.shape) for ci, a in per.items()}
            arrays[f"{name}/out/{k}"] = np.concatenate([a.ravel() for a in per.values()])
        entry["end"] = {"qp_failures": sp.qp_failures, "soft_count": sp.soft_count, "cycles": sp.cycles}
        entry["recorded_with"] = f"{entry.get('recorded_with', '')}; outputs re-recorded: {note}".strip("; ")
    arrays["index"] = np.array(json.dumps(index))
    np.savez_compressed(path, **arrays)
    return index


def _use_reference(ref_dir: str) -> None:
    """Record with a reference copy of the planning package (``<ref_dir>/planning_ref``, imports
    renamed): the planner logic to be reproduced, on the modules before the speed work."""
    import importlib
    import sys
    sys.path.insert(0, ref_dir)
    g = globals()
    pl = importlib.import_module("planning_ref.planner")
    mj = importlib.import_module("planning_ref.minjerk")
    sf = importlib.import_module("planning_ref.safety")
    g.update(SwingPlanner=pl.SwingPlanner, PlannerParams=pl.PlannerParams, MinJerkPlanner=mj.MinJerkPlanner,
             MinJerkParams=mj.MinJerkParams, JointLimits=sf.JointLimits,
             RECORDED_WITH=f"reference copy {ref_dir}/planning_ref")


if __name__ == "__main__":
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--ref", help="directory holding a reference package planning_ref to record with")
    ap.add_argument("--only", help="record only the cases whose name contains this, merged into the file")
    ap.add_argument("--compare", metavar="NPZ", help="replay a recorded fixture and print how the planner differs")
    ap.add_argument("--rerecord", metavar="NOTE", help="keep the recorded inputs, write the outputs of the planner now")
    a = ap.parse_args()
    if a.compare:
        rows = compare(Path(a.compare))
        for name, r in rows.items():
            print(f"{name:24s} {r['cycles']:4d} cycles, {r['differ']:4d} differ > 1e-9 (max {r['max']:.2g}); "
                  f"QPs {r['qps'][0]} -> {r['qps'][1]}; {r['status']}")
        raise SystemExit(0)
    if a.rerecord:
        rerecord(note=a.rerecord)
        print(f"re-recorded the outputs of {PATH}")
        raise SystemExit(0)
    if a.ref:
        _use_reference(a.ref)
    chosen = [n for n in CASES if a.only in n] if a.only else None
    idx = record(names=chosen, merge=chosen is not None)
    n = sum(sum(len(s["cycles"]) for s in v["swings"]) for v in idx.values())
    print(f"wrote {PATH} ({PATH.stat().st_size / 1e6:.2f} MB): {len(idx)} cases, {n} cycles")
