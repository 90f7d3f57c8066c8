"""Estimation timings: the EKF step (predict + updates + projection), the projection alone, and the
runner's per-sample cost (message assembly + step + EstimateLeg), on a synthetic walk.

``run(quick)`` returns medians and p99s in µs (wall clock, ``perf_counter``),
plus the same step's CPU-time median (``thread_time``: the figure to compare
across runs on a shared machine; its resolution is coarse, so no p99), the
fraction of steps that needed piqp (an inequality bound), and the heel/toe
RMSE in swing of that walk with and without the LIDAR.  Goal: step p99 ≤ 150 µs.
"""
from __future__ import annotations

import gc
import math
import time

import numpy as np


def _pct(us, prefix):
    a = np.asarray(us)
    return {f"{prefix}_median_us": round(float(np.median(a)), 1), f"{prefix}_p99_us": round(float(np.percentile(a, 99)), 1)}


def run(quick: bool = False) -> dict:
    from schemas.messages import Imu, Joints, Lidar, Load
    from services.common.config import Config
    from services.estimation.ekf import LegEKF, StanceDetector
    from services.estimation.runner import EstimationRunner
    from services.estimation.synthetic import make_walk, run_ekf, swing_rmse_mm

    w = make_walk(3 if quick else 10, seed=5)
    n = w.t.size
    det = StanceDetector()
    args = [(float(w.t[i]), w.gyro[i].tolist(), w.accel[i].tolist(), float(w.knee[i]), float(w.ankle[i]),
             float(w.lidar[i]), True, det.update(float(w.fz[i]))) for i in range(n)]
    out: dict = {"samples": n}

    # ---- the EKF step
    ekf = LegEKF()
    wall, cpu = [], []
    pc, tt = time.perf_counter, time.thread_time
    gc_was = gc.isenabled()
    gc.disable()            # a collection pause is the runtime's, not the filter's; reported separately below
    try:
        for a in args:
            c0, t0 = tt(), pc()
            ekf.step(*a)
            t1, c1 = pc(), tt()
            wall.append((t1 - t0) * 1e6)
            cpu.append((c1 - c0) * 1e6)
    finally:
        if gc_was:
            gc.enable()
    out.update(_pct(wall, "ekf_step"))
    out["ekf_step_cpu_median_us"] = round(float(np.median(cpu)), 1)
    out["ekf_step_piqp_fraction"] = round(ekf.projector.stats.qp_calls / n, 3)
    out["ekf_projection_unconverged"] = ekf.projector.stats.unconverged

    # ---- the projection alone, on the states and covariances of a re-run
    ekf2 = LegEKF()
    samples = []
    orig = ekf2.project

    def capture(x, S, ct, ch, txy):
        samples.append((x.copy(), S.copy(), ct, ch, txy))
        return orig(x, S, ct, ch, txy)

    ekf2.project = capture
    for a in args[: min(n, 3000)]:
        ekf2.step(*a)
    proj = LegEKF()
    times = []
    for x, S, ct, ch, txy in samples:
        t0 = pc()
        proj.project(x, S, ct, ch, txy)
        times.append((pc() - t0) * 1e6)
    out.update(_pct(times, "projection"))

    # ---- the runner: message assembly + step + EstimateLeg, as the service does per sample
    r = EstimationRunner(Config())
    deg = 180 / math.pi
    per = []
    for i in range(min(n, 3000)):
        t = float(w.t[i])
        msgs = (Imu(t=t, gyro=w.gyro[i].tolist(), accel=w.accel[i].tolist()), Lidar(t=t, range_m=float(w.lidar[i]), valid=True),
                Joints(t=t, knee_deg=float(w.knee[i]) * deg, knee_vel_dps=0.0, ankle_deg=float(w.ankle[i]) * deg,
                       ankle_vel_dps=0.0), Load(t=t, force_n=[0.0, 0.0, float(w.fz[i])]))
        t0 = pc()
        r.on_imu(msgs[0])
        r.on_lidar(msgs[1])
        r.on_joints(msgs[2])
        r.on_load(msgs[3])
        per.append((pc() - t0) * 1e6)
    out.update(_pct(per, "runner_sample"))

    # ---- accuracy of this walk (after two strides of convergence)
    if not quick:
        n0 = int(np.flatnonzero(w.stance_index == 2)[0])
        for use_lidar, key in ((True, "synthetic_heel_toe_rmse_mm"), (False, "synthetic_heel_toe_rmse_mm_no_lidar")):
            est = run_ekf(LegEKF(), w, use_lidar=use_lidar)
            out[key] = round(swing_rmse_mm(w, {k: v[n0:] for k, v in est.items()}, start=n0), 2)
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
