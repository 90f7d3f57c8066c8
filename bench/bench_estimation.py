"""Estimation timings: the EKF step (predict + updates + projection), the projection alone, piqp alone, and the
runner's per-sample cost (message assembly + step + EstimateLeg), on a synthetic walk.

``run(quick)`` returns p50s and p99s in µs, wall clock (``perf_counter``) and CPU time of the thread
(``thread_time_ns``: unlike the wall clock it excludes the time the process is preempted, so on a shared
machine it is the figure to compare across runs; the wall p99 there mostly measures the other processes):

* ``ekf_step_*``: one :meth:`LegEKF.step` (goal: wall p99 ≤ 150 µs), also split into swing and stance-toe
  steps, with the fractions of steps whose projection was skipped (already feasible), needed the exact
  active-set solve, or piqp;
* ``projection_*``: :meth:`LegEKF.project` alone, on the states and covariances of the same walk;
* ``piqp_*``: the projector's piqp path alone (whitening + update + solve) on the phase-1 QP of every one of
  those projections, and ``piqp_solve_*`` the ``update`` + ``solve`` calls only — what the projection would
  cost with ``ekf.projection_solver = piqp`` on every step instead of the closed-form solves;
* ``runner_sample_*``: the four sensor messages of a sample through :class:`EstimationRunner`;
* the heel/toe RMSE in swing of that walk with and without the LIDAR (not in quick mode);
* issue 23, reference against compiled, in the same run: ``compiled_step_cpu_*`` one kernel call per sample
  (``ekf_step_cpu_*`` is the reference's), ``{reference,compiled}_batch10_cpu_*`` a 10-frame sensor batch
  (ten ``LegEKF.step`` in a row against one ``CompiledLegEKF.step_frames``), and
  ``{reference,compiled}_runner_batch_cpu_*`` the service's whole per-batch work (frames in, ten
  ``EstimateLeg`` out, :meth:`EstimationRunner.on_frames`).

The garbage collector is off while timing (a collection pause is the runtime's, not the filter's).
"""
from __future__ import annotations

import gc
import math
import time

import numpy as np


def _pct(us, prefix):
    a = np.asarray(us, float)
    if a.size == 0:
        return {}
    return {f"{prefix}_p50_us": round(float(np.median(a)), 1), f"{prefix}_p99_us": round(float(np.percentile(a, 99)), 1)}


def _timed(fn, items):
    """Wall and thread-CPU µs of fn(*item) for each item."""
    pc, tt = time.perf_counter, time.thread_time_ns
    wall, cpu = [], []
    for a in items:
        c0, t0 = tt(), pc()
        fn(*a)
        t1, c1 = pc(), tt()
        wall.append((t1 - t0) * 1e6)
        cpu.append((c1 - c0) / 1e3)
    return wall, cpu


def run(quick: bool = False) -> dict:
    from schemas.messages import Imu, Joints, Lidar, Load
    from services.common.config import Config
    from services.estimation.ekf import LegEKF, StanceDetector
    from services.estimation.projection import Projector
    from services.estimation.runner import EstimationRunner
    from services.estimation.synthetic import make_walk, run_ekf, swing_rmse_mm

    w = make_walk(3 if quick else 10, seed=5)
    n = w.t.size
    det = StanceDetector()
    args = [(float(w.t[i]), w.gyro[i].tolist(), w.accel[i].tolist(), float(w.knee[i]), float(w.ankle[i]),
             float(w.lidar[i]), True, det.update(float(w.fz[i]))) for i in range(n)]
    out: dict = {"samples": n}
    gc_was = gc.isenabled()
    gc.disable()
    try:
        # ---- the EKF step
        ekf = LegEKF()
        toe = []
        step = ekf.step

        def one(*a):
            toe.append(step(*a).toe_active)

        wall, cpu = _timed(one, args)
        out.update(_pct(wall, "ekf_step"))
        out.update(_pct(cpu, "ekf_step_cpu"))
        out["ekf_step_cpu_mean_us"] = round(float(np.mean(cpu)), 1)
        toe_a = np.array(toe)
        out.update(_pct(np.asarray(cpu)[~toe_a], "ekf_step_swing_cpu"))
        out.update(_pct(np.asarray(cpu)[toe_a], "ekf_step_stance_toe_cpu"))
        ps = ekf.projector.stats
        out["ekf_step_projection_skipped_fraction"] = round(ps.skipped / n, 3)
        out["ekf_step_active_set_fraction"] = round(ps.active_set_solves / n, 3)
        out["ekf_step_piqp_fraction"] = round(ps.qp_calls / n, 3)
        out["ekf_projection_unconverged"] = ps.unconverged

        # ---- the projection alone, on the states and covariances of a re-run
        ekf2 = LegEKF()
        samples = []
        orig = ekf2._project_unit

        def capture(x, S, ct, ch, txy):
            samples.append((x.copy(), S.copy(), ct, ch, txy))
            return orig(x, S, ct, ch, txy)

        ekf2._project_unit = capture
        for a in args[: min(n, 3000)]:
            ekf2.step(*a)
        proj = LegEKF()
        wall, cpu = _timed(proj.project, samples)
        out.update(_pct(wall, "projection"))
        out.update(_pct(cpu, "projection_cpu"))

        # ---- piqp alone: the phase-1 QP (eqs. 21-23, linearised at the normalised state) of each projection
        pq = Projector(solver="piqp", unit_block=slice(0, 4))
        problems = []
        for x, S, ct, ch, txy in samples:
            x = x.copy()
            x[:4] /= np.linalg.norm(x[:4])
            g, J, n_eq = proj.constraints(ct, ch, txy)(x)
            A, G_in = J[:n_eq], J[n_eq:]
            problems.append((x, S, A, A @ x - np.array(g[:n_eq]), -G_in, np.array(g[n_eq:]) - G_in @ x))
        wall, cpu = _timed(pq._piqp, problems)
        out.update(_pct(wall, "piqp"))
        out.update(_pct(cpu, "piqp_cpu"))
        out["piqp_failures"] = pq.stats.qp_failures
        whitened = [pq.piqp_problem(*p) for p in problems]

        def solve_only(L, prob):
            pq.pool.solve(prob)

        wall, cpu = _timed(solve_only, whitened)
        out.update(_pct(wall, "piqp_solve"))
        out.update(_pct(cpu, "piqp_solve_cpu"))

        # ---- the runner: message assembly + step + EstimateLeg, as the service does per sample
        r = EstimationRunner(Config())
        deg = 180 / math.pi
        msgs = []
        for i in range(min(n, 3000)):
            t = float(w.t[i])
            msgs.append((Imu(t=t, gyro=w.gyro[i].tolist(), accel=w.accel[i].tolist()),
                         Lidar(t=t, range_m=float(w.lidar[i]), valid=True),
                         Joints(t=t, knee_deg=float(w.knee[i]) * deg, knee_vel_dps=0.0,
                                ankle_deg=float(w.ankle[i]) * deg, ankle_vel_dps=0.0),
                         Load(t=t, force_n=[0.0, 0.0, float(w.fz[i])])))
        on = r.on_message

        def sample(a, b, c, d):
            on(a)
            on(b)
            on(c)
            on(d)

        wall, cpu = _timed(sample, msgs)
        out.update(_pct(wall, "runner_sample"))
        out.update(_pct(cpu, "runner_sample_cpu"))
        out.update(_compiled_vs_reference(args, w))
    finally:
        if gc_was:
            gc.enable()

    # ---- accuracy of this walk (after two strides of convergence)
    if not quick:
        n0 = int(np.flatnonzero(w.stance_index == 2)[0])
        for use_lidar, key in ((True, "synthetic_heel_toe_rmse_mm"), (False, "synthetic_heel_toe_rmse_mm_no_lidar")):
            est = run_ekf(LegEKF(), w, use_lidar=use_lidar)
            out[key] = round(swing_rmse_mm(w, {k: v[n0:] for k, v in est.items()}, start=n0), 2)
    return out


def _compiled_vs_reference(args, w) -> dict:
    """The compiled kernel against the reference on the same samples (issue 23)."""
    from schemas.messages import SensorFrame
    from services.common.config import Config
    from services.estimation import kernel_layout as K
    from services.estimation.compiled import CompiledLegEKF, frame_row
    from services.estimation.ekf import LegEKF
    from services.estimation.runner import EstimationRunner

    out: dict = {}
    n = len(args)
    inp = np.zeros((n, K.NI))
    for i, a in enumerate(args):
        frame_row(inp[i], *a, False)
    res = np.zeros((n, K.NO))
    c = CompiledLegEKF()
    batch = c._batch
    one = [(c.sf, c.si, c.cnt, c.pa, c.md, inp[i:i + 1], res[i:i + 1], 0) for i in range(n)]
    _, cpu = _timed(batch, one)
    out.update(_pct(cpu, "compiled_step_cpu"))
    r = LegEKF()
    step = r.step

    def ten_ref(lo, hi):
        for a in args[lo:hi]:
            step(*a)

    c2 = CompiledLegEKF()

    def ten_compiled(lo, hi):
        c2.step_frames(inp[lo:hi], res[lo:hi])

    spans = [(lo, lo + 10) for lo in range(0, n - 9, 10)]
    for name, fn in (("reference", ten_ref), ("compiled", ten_compiled)):
        _, cpu = _timed(fn, spans)
        out.update(_pct(cpu, f"{name}_batch10_cpu"))
    deg = 180 / math.pi
    frames = [SensorFrame(t=float(w.t[i]), gyro=w.gyro[i].tolist(), accel=w.accel[i].tolist(),
                          range_m=float(w.lidar[i]), lidar_valid=True, knee_deg=float(w.knee[i]) * deg,
                          knee_vel_dps=0.0, ankle_deg=float(w.ankle[i]) * deg, ankle_vel_dps=0.0,
                          force_n=[0.0, 0.0, float(w.fz[i])]) for i in range(n)]
    for kernel in ("reference", "compiled"):
        cfg = Config()
        cfg.set("ekf.kernel", kernel)
        run_frames = EstimationRunner(cfg).on_frames
        _, cpu = _timed(run_frames, [(frames[lo:hi],) for lo, hi in spans])
        out.update(_pct(cpu, f"{kernel}_runner_batch_cpu"))
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
