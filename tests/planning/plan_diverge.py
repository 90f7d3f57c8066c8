"""Where does a replay of the recorded planner cycles first leave the recording's bits?

For every cycle of ``data/plan_cycles.npz``, replayed forced (:func:`tests.planning.plan_fixture.replay_cases`),
the planner's work is a stream of stages in the order it runs them:

* ``inputs``: the arrays handed to :meth:`SwingPlanner.plan` (forecast, states);
* ``ik <joint>``: the IK roots and intervals of a joint (eqs. 27–28), as :func:`joint_bounds` returns them;
* ``qp data``: the arrays of a QP (P, c, A, b, G, bounds; eqs. 34–47), as handed to piqp;
* ``qp solve``: piqp's solution of it.

``data/plan_stages.npz`` holds an 8-byte digest of every stage, written on the machine (and piqp build)
that recorded the fixture's outputs.  :func:`first_divergence` replays and names the first stage whose
bits differ: on a machine whose planner disagrees with the recording, it says whether the cause is
upstream of piqp (the inputs, numpy's IK, the QP's arrays) or piqp's own arithmetic.

    python -m tests.planning.plan_diverge            # report, per case, the first stage that differs
    python -m tests.planning.plan_diverge --record   # rewrite data/plan_stages.npz (with the fixture)
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

import services.planning.planner as planner_mod
from tests.planning.plan_fixture import load, plan_kwargs, replay, replay_cases

PATH = Path(__file__).with_name("data") / "plan_stages.npz"


def _digest(*arrays) -> int:
    h = hashlib.blake2b(digest_size=8)
    for a in arrays:
        if a is None:
            h.update(b"none")
        elif isinstance(a, tuple):
            h.update(np.asarray(a, float).tobytes())
        else:
            h.update(np.ascontiguousarray(np.asarray(a, float)).tobytes())
    return int.from_bytes(h.digest(), "little", signed=True)


def stages(index: dict, arrays: dict, name: str) -> list[list[tuple[str, int]]]:
    """Per cycle, the list of (stage, digest) of one case's forced replay with the planner as it is."""
    entry = index[name]
    sp = replay(entry["setup"])
    events: list[tuple[str, int]] = []
    sp._pool.on_solve = lambda prob, res, status: events.extend([
        ("qp data", _digest(prob.P, prob.c, prob.A, prob.b, prob.G, prob.h_l, prob.h_u, prob.x_l)),
        ("qp solve", _digest(np.array(res.x)) if status == "PIQP_SOLVED" else 0)])
    orig = planner_mod.joint_bounds

    def traced(leg, joint, *a, **k):
        b = orig(leg, joint, *a, **k)
        events.append((f"ik {joint}", _digest(b.toe.lower, b.toe.upper, b.heel.lower, b.heel.upper,
                                              b.intervals_lo, b.intervals_hi)))
        return b

    out: list[list[tuple[str, int]]] = []
    planner_mod.joint_bounds = traced
    try:
        cyc_inputs = [(si, cyc) for si, s in enumerate(entry["swings"]) for cyc in s["cycles"]]
        for item in replay_cases(index, arrays, name, forced=True, planner=sp):
            if not isinstance(item, tuple):
                break
            c = item[0]
            si, cyc = cyc_inputs[c]
            arr = {k: arrays[f"{name}/swing{si}/{k}"] for k in ("t", "thigh", "hip", "nominal", "rate", "duration")}
            kw = plan_kwargs(arr, cyc, entry["opt"])
            inputs = ("inputs", _digest(*(kw[k] for k in sorted(kw) if not isinstance(kw[k], (bool, str)))))
            out.append([inputs] + events)
            events.clear()
    finally:
        planner_mod.joint_bounds = orig
    return out


def record(path: Path = PATH) -> None:
    index, arrays = load()
    doc = {name: stages(index, arrays, name) for name in sorted(index)}
    np.savez_compressed(path, stages=np.array(json.dumps(doc)))


def first_divergence(index: dict, arrays: dict, name: str, recorded: dict) -> tuple[int, str] | None:
    """(cycle, stage) of the first stage whose bits differ from the recording's, or None."""
    for c, (got, want) in enumerate(zip(stages(index, arrays, name), recorded[name])):
        for g, w in zip(got, want):
            if g[0] != w[0]:
                return c, f"{g[0]} (recorded: {w[0]})"
            if g[1] != w[1]:
                return c, g[0]
        if len(got) != len(want):
            return c, f"{len(got)} stages, recorded {len(want)}"
    return None


def load_stages(path: Path = PATH) -> dict:
    return json.loads(str(np.load(path)["stages"]))


if __name__ == "__main__":
    import argparse
    import sys

    from services.common import qp
    ap = argparse.ArgumentParser()
    ap.add_argument("--record", action="store_true")
    ap.add_argument("--build", choices=list(qp.PIQP_BUILDS), help="piqp build to replay with")
    a = ap.parse_args()
    if a.build:
        qp.use_piqp_build(a.build)
    if a.record:
        record()
        print(f"wrote {PATH} with piqp {qp.piqp_build()}")
        sys.exit(0)
    idx, arr = load()
    rec = load_stages()
    for n in sorted(idx):
        d = first_divergence(idx, arr, n, rec)
        print(f"{n:24s} " + ("bit for bit as recorded" if d is None else f"first differs at cycle {d[0]}: {d[1]}"))
