"""Planner timings: the 100 Hz cycle (IK bounds, regions, Dijkstra, QPs) per mode, and piqp on the same QPs.

Drives :class:`SwingPlanner` over synthetic swings (services.planning.scenarios) with the joints
following each plan, at 100 Hz, with what the planning node passes: the hip forecast, a GP-prior
stand-in (the swing without its drop) with the measured hip rate (hip persistence, drop
extrapolation) and ``with_bounds`` (``plan/bounds``).  Per mode, from ``run(quick)``:

* ``<mode>_cycle_ms_median`` / ``_p99`` / ``_min``: wall time of one ``SwingPlanner.plan`` call;
* ``<mode>_cycle_cpu_ms_*``: the same in CPU time of the thread (``time.thread_time``).  On this shared
  2-core machine the wall clock includes other engineers' load (``load_avg_1min`` is reported, before
  and after); the thread CPU time excludes the time the process is preempted and is the figure to
  compare across runs (it still grows with the load's cache and core contention);
* ``<mode>_piqp_ms_*``: time inside piqp (setup + solve, wall) per cycle, as the planner measures it,
  ``<mode>_piqp_per_qp_ms_*`` per QP, ``<mode>_overhead_ms_*`` the cycle's wall time outside piqp, and
  ``<mode>_piqp_share`` = Σ piqp / Σ cycle (wall);
* ``<mode>_piqp_alone_*``: piqp by itself (a reused solver: setup + solve) on the very QPs those cycles
  solved, recorded on a second pass: per QP and summed per cycle, wall and thread CPU, and
  ``<mode>_piqp_alone_cpu_share`` = Σ piqp-alone CPU / Σ cycle CPU;
* ``<mode>_qps_per_cycle``, status counts, and the counterfactual outcome on the synthetic elicitation
  set (``<mode>_swings_touching``: swings whose toe or heel goes below ground before the landing
  approach, joints following the plan perfectly and the forecast exact) next to
  ``minjerk_swings_touching``.

Issue 23, before and after in the same run: ``<mode>_before_*`` are the same cycles as before issue 23: the
numpy IK bounds (``planner.kernel = reference``) and the equality rows handed to piqp unscaled
(``spline_qp.EQUALITY_ROW_SCALING = False``: θ, θ̇, θ̈ rows of norm up to ΔT⁻², where piqp needed up to three
times the iterations); ``<mode>_*`` is the compiled IK and the unit-norm rows; ``<mode>_piqp_iter_*`` piqp's
iterations per QP, by the planner's own count.

The garbage collector is off while timing (a collection pause is the runtime's, not the planner's).
Goal (issue 6): cycle p99 ≤ 1 ms alternating, ≤ 2 ms joint.
"""
from __future__ import annotations

import gc
import math
import os
import time
from collections import Counter

import numpy as np

from services.planning.planner import PlannerParams, SwingPlanner
from services.planning.scenarios import (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, TOE_OFF_KNEE, TOE_OFF_KNEE_VEL,
                                         follow, synthetic_swing)
from services.common.qp import SolverPool
from services.planning import spline_qp


def _stats(prefix: str, xs) -> dict:
    a = np.asarray(xs, float)
    if a.size == 0:
        return {}
    return {f"{prefix}_median": round(float(np.median(a)), 4), f"{prefix}_p99": round(float(np.percentile(a, 99)), 4),
            f"{prefix}_min": round(float(a.min()), 4)}


def _swings(quick: bool):
    rng = np.random.default_rng(7)
    n = 6 if quick else 30
    out = []
    for _ in range(n):
        out.append(synthetic_swing(drop_m=float(rng.uniform(0.0, 0.09)), drop_onset_s=float(rng.uniform(0.02, 0.12)),
                                   drop_len_s=float(rng.uniform(0.15, 0.3)), duration_s=float(rng.uniform(0.36, 0.44)),
                                   thigh_scale=float(rng.uniform(0.9, 1.1))))
    return out


def _cycles(sp: SwingPlanner, swings, on_result=None):
    """The closed loop: yields (plan's args, kwargs) per cycle; ``on_result`` gets each result."""
    for sw in swings:
        D = sw.duration_s
        prior = synthetic_swing(0.0, duration_s=D).hip        # what the GP expects without a drop
        rate = np.gradient(sw.hip, sw.t)
        sp.reset()
        sp.start_swing(D, (TOE_OFF_KNEE, TOE_OFF_KNEE_VEL, 0.0), (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, 0.0))
        knee, ankle = sp.knee, sp.ankle
        for i in range(0, int(D * 1000), 10):
            t = sw.t[i]
            ft = sw.t[i::10]
            args = (t, D, (knee.eval(t), knee.eval(t, 1)), (ankle.eval(t), ankle.eval(t, 1)), ft,
                    sw.thigh[i::10], np.full(ft.size, math.radians(2.0)), sw.hip[i::10], np.full(ft.size, 0.01))
            kw = {"with_bounds": True, "height_prior": prior[i::10], "height_rate": float(rate[i])}
            res = yield args, kw
            knee, ankle = res.knee, res.ankle


def _time_mode(params: PlannerParams, swings) -> dict:
    sp = SwingPlanner(params=params)
    pool_solve = sp._pool.solve

    def counted(prob):
        sol = pool_solve(prob)
        iters.append(sol.iterations)
        return sol

    sp._pool.solve = counted
    wall, cpu, piqp, per_qp, nqp, iters = [], [], [], [], [], []
    statuses: Counter = Counter()
    loop = _cycles(sp, swings)
    item = next(loop, None)
    while item is not None:
        args, kw = item
        c0 = time.thread_time()
        w0 = time.perf_counter()
        res = sp.plan(*args, **kw)
        w1 = time.perf_counter()
        c1 = time.thread_time()
        if res.n_qp:                  # n_qp == 0: the landing hold, no planning happened
            wall.append((w1 - w0) * 1e3)
            cpu.append((c1 - c0) * 1e3)
            piqp.append(res.qp_ms)
            per_qp.append(res.qp_ms / res.n_qp)
            nqp.append(res.n_qp)
            statuses[res.status] += 1
        item = _send(loop, res)
    out = {}
    out.update(_stats("cycle_ms", wall))
    out.update(_stats("cycle_cpu_ms", cpu))
    out.update(_stats("piqp_ms", piqp))
    out.update(_stats("piqp_per_qp_ms", per_qp))
    out.update(_stats("piqp_iter", iters))
    out.update(_stats("overhead_ms", np.asarray(wall) - np.asarray(piqp)))
    out["piqp_share"] = round(float(np.sum(piqp) / np.sum(wall)), 3) if wall else 0.0
    out["qps_per_cycle"] = round(float(np.mean(nqp)), 2) if nqp else 0.0
    out["cycles"] = len(wall)
    out["qp_failures"] = sp.qp_failures
    for k, v in sorted(statuses.items()):
        out[f"status_{k}"] = v
    out["_cpu"] = cpu
    return out


def _send(gen, value):
    try:
        return gen.send(value)
    except StopIteration:
        return None


class _Recorder:
    """A piqp solver stand-in that records every problem set up on it (copies: the planner reuses buffers)."""

    def __init__(self, solver, log: list):
        self._s = solver
        self._log = log
        self.settings = solver.settings

    def setup(self, *args, **kw):
        self._log[-1].append((tuple(np.array(a, copy=True, order="F") for a in args),
                              {k: np.array(v, copy=True) for k, v in kw.items()}))
        self._s.setup(*args, **kw)

    def solve(self):
        return self._s.solve()

    @property
    def result(self):
        return self._s.result


class _RecordingPool(SolverPool):
    def __init__(self, log: list):
        super().__init__()
        self._log = log

    def get(self, key):
        return _Recorder(super().get(key), self._log)


def _piqp_alone(params: PlannerParams, swings, cycle_cpu) -> dict:
    """piqp by itself on the QPs of the same cycles (a second, recording pass: same inputs, same QPs)."""
    sp = SwingPlanner(params=params)
    log: list = []
    sp._pool = _RecordingPool(log)
    loop = _cycles(sp, swings)
    item = next(loop, None)
    while item is not None:
        log.append([])
        res = sp.plan(*item[0], **item[1])
        if not res.n_qp:
            log.pop()
        item = _send(loop, res)
    pool = SolverPool()
    for qps in log[:3]:               # warm the solvers of every shape
        for a, k in qps:
            s = pool.get((a[0].shape[0], a[2].shape[0], a[4].shape[0], "x_l" in k))
            s.setup(*a, **k)
            s.solve()
    per_w, per_c, cyc_w, cyc_c = [], [], [], []
    for qps in log:
        sw = sc = 0.0
        for a, k in qps:
            s = pool.get((a[0].shape[0], a[2].shape[0], a[4].shape[0], "x_l" in k))
            c0 = time.thread_time()
            w0 = time.perf_counter()
            s.setup(*a, **k)
            s.solve()
            w1 = time.perf_counter()
            c1 = time.thread_time()
            per_w.append((w1 - w0) * 1e3)
            per_c.append((c1 - c0) * 1e3)
            sw += per_w[-1]
            sc += per_c[-1]
        cyc_w.append(sw)
        cyc_c.append(sc)
    out = {}
    out.update(_stats("piqp_alone_per_qp_ms", per_w))
    out.update(_stats("piqp_alone_per_qp_cpu_ms", per_c))
    out.update(_stats("piqp_alone_cycle_ms", cyc_w))
    out.update(_stats("piqp_alone_cycle_cpu_ms", cyc_c))
    if len(cyc_c) == len(cycle_cpu) and cycle_cpu:
        out["piqp_alone_cpu_share"] = round(float(np.sum(cyc_c) / np.sum(cycle_cpu)), 3)
    out["piqp_alone_qps"] = len(per_w)
    return out


def run(quick: bool = False) -> dict:
    swings = _swings(quick)
    res: dict = {"load_avg_1min": round(os.getloadavg()[0], 2)}
    modes = {
        "alternating": PlannerParams(mode="alternating"),
        "joint": PlannerParams(mode="joint"),
    }
    if not quick:
        modes["alternating_unc"] = PlannerParams(mode="alternating", uncertainty_margin="on")
        modes["joint_nounc"] = PlannerParams(mode="joint", uncertainty_margin="off")
    gc_was = gc.isenabled()
    gc.disable()
    try:
        # warm-up (imports, piqp's first setups)
        _time_mode(modes["alternating"], swings[:1])
        _time_mode(modes["joint"], swings[:1])
        for name, p in modes.items():
            timed = _time_mode(p, swings)
            cpu = timed.pop("_cpu")
            for k, v in timed.items():
                res[f"{name}_{k}"] = v
            if name in ("alternating", "joint"):
                for k, v in _piqp_alone(p, swings, cpu).items():
                    res[f"{name}_{k}"] = v
        # the same cycles as before issue 23: numpy IK bounds, unscaled equality rows
        spline_qp.EQUALITY_ROW_SCALING = False
        try:
            for name in ("alternating", "joint"):
                timed = _time_mode(PlannerParams(mode=name, kernel="reference"), swings)
                timed.pop("_cpu")
                for k, v in timed.items():
                    res[f"{name}_before_{k}"] = v
        finally:
            spline_qp.EQUALITY_ROW_SCALING = True
    finally:
        if gc_was:
            gc.enable()
    res["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    # counterfactual outcome on the same swings (exact forecast, perfect tracking)
    sp = SwingPlanner()
    res["minjerk_swings_touching"] = sum(follow(sp, sw, reactive=False).min_clearance_m < 0 for sw in swings)
    for name in ("alternating", "joint"):
        sp = SwingPlanner(params=modes[name])
        res[f"{name}_swings_touching"] = sum(follow(sp, sw).min_clearance_m < 0 for sw in swings)
    res["swings"] = len(swings)
    return res


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
