"""Planner timings: the 100 Hz cycle (bounds, regions, Dijkstra, QPs) per mode, and piqp's share.

Drives :class:`SwingPlanner` over synthetic swings (services.planning.scenarios) with
the joints following each plan, at 100 Hz, as the node would.  Reports, per mode:

* ``<mode>_cycle_ms_median`` / ``_p99``: wall time of one ``SwingPlanner.plan`` call
  (with ``plan/bounds`` data, as the node runs it);
* ``<mode>_cycle_cpu_ms_median`` / ``_p99``: the same in process CPU time — on this
  shared 2-core machine wall time includes other engineers' load (``load_avg_1min``
  is reported; ``_min`` is the best case, the closest to an idle machine);
* ``<mode>_piqp_ms_median`` / ``_p99``: time inside piqp (setup + solve) per cycle, and
  ``<mode>_piqp_per_qp_ms_median`` per QP;
* ``<mode>_qps_per_cycle``, status counts, and the counterfactual outcome on the
  synthetic elicitation set (``<mode>_swings_touching``: swings whose toe or heel goes
  below ground before the landing approach, joints following the plan perfectly and
  the forecast exact) next to ``minjerk_swings_touching``.
"""
from __future__ import annotations

import math
import os
import time
from collections import Counter

import numpy as np

from services.planning.planner import PlannerParams, SwingPlanner
from services.planning.scenarios import (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, TOE_OFF_KNEE, TOE_OFF_KNEE_VEL,
                                         follow, synthetic_swing)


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


def _time_mode(params: PlannerParams, swings) -> dict:
    sp = SwingPlanner(params=params)
    wall, cpu, piqp, per_qp, nqp = [], [], [], [], []
    statuses: Counter = Counter()
    for sw in swings:
        D = sw.duration_s
        sp.reset()
        sp.start_swing(D, (TOE_OFF_KNEE, TOE_OFF_KNEE_VEL, 0.0), (TOE_OFF_ANKLE, TOE_OFF_ANKLE_VEL, 0.0))
        knee, ankle = sp.knee, sp.ankle
        for i in range(0, int(D * 1000), 10):
            t = sw.t[i]
            ft = sw.t[i::10]
            args = (t, D, (knee.eval(t), knee.eval(t, 1)), (ankle.eval(t), ankle.eval(t, 1)), ft,
                    sw.thigh[i::10], np.full(ft.size, math.radians(2.0)), sw.hip[i::10], np.full(ft.size, 0.01))
            c0 = time.process_time()
            w0 = time.perf_counter()
            res = sp.plan(*args)
            w1 = time.perf_counter()
            c1 = time.process_time()
            knee, ankle = res.knee, res.ankle
            if res.n_qp == 0:
                continue   # the landing hold: no planning happened
            wall.append((w1 - w0) * 1e3)
            cpu.append((c1 - c0) * 1e3)
            piqp.append(res.qp_ms)
            per_qp.append(res.qp_ms / res.n_qp)
            nqp.append(res.n_qp)
            statuses[res.status] += 1
    out = {}
    out.update(_stats("cycle_ms", wall))
    out.update(_stats("cycle_cpu_ms", cpu))
    out.update(_stats("piqp_ms", piqp))
    out.update(_stats("piqp_per_qp_ms", per_qp))
    out["qps_per_cycle"] = round(float(np.mean(nqp)), 2) if nqp else 0.0
    out["cycles"] = len(wall)
    out["qp_failures"] = sp.qp_failures
    for k, v in sorted(statuses.items()):
        out[f"status_{k}"] = v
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
    # warm-up (imports, piqp's first setup)
    _time_mode(modes["alternating"], swings[:1])
    for name, p in modes.items():
        for k, v in _time_mode(p, swings).items():
            res[f"{name}_{k}"] = v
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
