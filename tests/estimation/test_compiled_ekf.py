"""The compiled EKF (services/estimation/kernel_*.py) against its plain numpy reference, LegEKF (issue 23).

* Step by step from the same state: the kernel's state is loaded into a fresh reference before every step;
  both step the same sample and must agree to 1e-9 relative (state, covariance, every published point),
  with the same counters (gates, anchors, re-initialisations, divergences, projection paths).
* Over whole streams, each filter on its own: every decision is identical (the counters after every step),
  and the state differs by no more than the rounding of each step propagated through the filter.  That
  propagation is measured, not assumed: the reference is run a second time from an initial state perturbed
  by ε₀ (relative), which gives the filter's gain from an early perturbation to the state G = max|Δx|/ε₀
  (its conditioning along this stream); each step's own rounding difference is bounded by the step test's
  1e-12, so the stream bound is G · steps · 1e-12.
* The streams include the faults the filter must survive (non-finite, saturated and missing IMU samples,
  LIDAR dropouts and out-of-range beams, bad encoders, a long run of wrong LIDAR ranges that makes the
  filter diverge and re-initialise at the next stance), so those decisions are compared too.
"""
import math

import numpy as np

from schemas.resolution import res
import pytest

from services.estimation import kernel_layout as K
from services.estimation.compiled import CompiledLegEKF, frame_row
from services.estimation.ekf import COUNTERS, LegEKF, StanceDetector
from services.estimation.synthetic import make_walk

STEP_RTOL = 1e-9


def _samples(seed: int, faults: bool, strides: int = 3):
    w = make_walk(strides, seed=seed)
    det = StanceDetector()
    rows = []
    for i in range(w.t.size):
        rows.append([float(w.t[i]), w.gyro[i].tolist(), w.accel[i].tolist(), float(w.knee[i]), float(w.ankle[i]),
                     float(w.lidar[i]), bool(w.lidar_valid[i]), det.update(float(w.fz[i])), False])
    if faults:
        rng = np.random.default_rng(seed)
        n = len(rows)
        for i in rng.choice(n, 12, replace=False):
            rows[i][1] = [math.nan, 0.0, 0.0]                      # a non-finite gyro sample
        for i in rng.choice(n, 8, replace=False):
            rows[i][8] = True                                      # flagged saturated
        for i in rng.choice(n, 4, replace=False):
            rows[i][1] = [40.0, 0.0, 0.0]                          # above the gyro's range
        for i in rng.choice(n, 30, replace=False):
            rows[i][5] = None                                      # LIDAR sample missing
        for i in rng.choice(n, 20, replace=False):
            rows[i][6] = False                                     # LIDAR dropout
        for i in rng.choice(n, 10, replace=False):
            rows[i][5] = 9.0                                       # beyond lidar_max_m
        for i in rng.choice(n, 10, replace=False):
            rows[i][3] = math.nan                                  # encoder glitch
        # 400 samples of a LIDAR reading 0.5 m long: gated 300 times in a row -> diverged, re-initialised
        for i in range(900, 1300):
            rows[i][5] = rows[i][5] + 0.5 if rows[i][5] is not None else None
    return rows


def _state(e):
    return np.concatenate([e.q, e.p, e.v])


def _points(e):
    return np.concatenate([np.asarray(e.points[k], float) for k in K.POINTS])


def _close(a, b, rtol, what):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(1.0, float(np.max(np.abs(b))))
    err = float(np.max(np.abs(a - b))) / scale
    assert err <= rtol, f"{what}: relative difference {err:.3g} > {rtol:.3g}"
    return err


def test_step_by_step_agreement_from_the_same_state():
    faults = True
    rows = _samples(3, faults)
    c = CompiledLegEKF()
    worst = 0.0
    for i, a in enumerate(rows):
        ref = c.to_reference(LegEKF(c.model, c.params))
        er = ref.step(*a)
        ec = c.step(*a)
        worst = max(worst, _close(_state(ec), _state(er), STEP_RTOL, f"state at step {i}"))
        _close(c.Sigma, ref.Sigma, STEP_RTOL, f"covariance at step {i}")
        _close(_points(ec), _points(er), STEP_RTOL, f"points at step {i}")
        assert (ec.toe_active, ec.stance, ec.lidar_used) == (er.toe_active, er.stance, er.lidar_used), i
        assert c.counters == ref.counters, i
        assert (c.diverged, c.why_diverged) == (ref.diverged, ref.why_diverged), i
    cnt = c.counters
    if faults:      # the faults were exercised, not skipped
        for k in ("imu_rejected", "imu_saturated", "joints_rejected", "lidar_invalid", "lidar_rejected",
                  "lidar_gated", "divergences", "reinits"):
            assert cnt[k] > 0, k
    assert cnt["projection_active_set"] > 0 and cnt["toe_used"] > 0
    assert worst < 1e-12          # what the stream bound below assumes per step


def _run_reference(rows, x0_scale=0.0):
    r = LegEKF()
    out, counters = [], []
    for i, a in enumerate(rows):
        e = r.step(*a)
        if i == 0 and x0_scale:
            r.x = r.x * (1.0 + x0_scale)                    # an early perturbation of ε₀ (relative)
        out.append(_state(e))
        counters.append(tuple(r.counters[k] for k in COUNTERS))
    return np.array(out), counters


def test_whole_stream_agreement_within_the_filters_conditioning():
    rows = _samples(4, True)
    ref, ref_counts = _run_reference(rows)
    eps0 = 1e-9
    pert, pert_counts = _run_reference(rows, eps0)
    if pert_counts == ref_counts:
        gain = max(1.0, float(np.max(np.abs(pert - ref))) / eps0)
    else:           # a decision flipped under ε₀: the stream is ill-conditioned there; use a plain bound
        gain = 1e3
    bound = gain * len(rows) * 1e-12
    c = CompiledLegEKF()
    got = []
    for i, a in enumerate(rows):
        got.append(_state(c.step(*a)))
        assert tuple(c.counters[k] for k in COUNTERS) == ref_counts[i], f"decisions differ at step {i}"
    err = float(np.max(np.abs(np.array(got) - ref)))
    print(f"stream of {len(rows)} steps: gain {gain:.3g}, bound {bound:.3g}, difference {err:.3g}")
    assert err <= bound, f"stream difference {err:.3g} > bound {bound:.3g} (gain {gain:.3g})"


def test_batch_entry_point_equals_stepping_one_by_one():
    rows = _samples(5, True, strides=2)
    one = CompiledLegEKF()
    ref_states = [_state(one.step(*a)) for a in rows]
    batch = CompiledLegEKF()
    inp = np.zeros((len(rows), K.NI))
    for i, a in enumerate(rows):
        frame_row(inp[i], *a)
    out = np.zeros((len(rows), K.NO))
    for s in range(0, len(rows), 10):
        batch.step_frames(inp[s:s + 10], out[s:s + 10])
    assert np.array_equal(out[:, K.O_X:K.O_X + K.N], np.array(ref_states))
    assert batch.counters == one.counters
    assert np.array_equal(batch.sf, one.sf) and np.array_equal(batch.si, one.si)


def test_reference_handover_round_trip_is_exact():
    """The state the kernel hands the reference (a step whose projection needs piqp) comes back unchanged."""
    rows = _samples(6, True, strides=2)
    c = CompiledLegEKF()
    for a in rows[:1500]:
        c.step(*a)
    sf, si, cnt = c.sf.copy(), c.si.copy(), c.cnt.copy()
    c.from_reference(c.to_reference(LegEKF()))
    assert np.array_equal(c.sf, sf) and np.array_equal(c.cnt, cnt)
    assert np.array_equal(np.delete(c.si, K.WHY), np.delete(si, K.WHY))


def test_piqp_projection_runs_the_reference_from_the_kernels_state():
    """ekf.projection_solver = piqp: every step is the reference's (the kernel has no piqp), state handed over."""
    rows = _samples(7, False, strides=2)[:600]
    ref = LegEKF()
    ref.set_params(ref.params.replace(projection_solver="piqp"))
    c = CompiledLegEKF(params=ref.params)
    for a in rows:
        er, ec = ref.step(*a), c.step(*a)
        assert np.array_equal(_state(ec), _state(er))
    assert c.reference_steps == len(rows)
    assert c.counters == ref.counters and c.counters["projection_qp_calls"] > 0


GRID = {"q": "est_quat", "p": "est_position", "v": "est_velocity", "hip": "est_position", "toe": "est_position",
        "heel": "est_position"}


def test_the_services_batch_path_publishes_the_references_estimates():
    """EstimationRunner.on_frames (one kernel call per sensor batch) against the reference stepped frame by frame."""
    from schemas.messages import SensorFrame
    from services.common.config import Config
    from services.estimation.runner import EstimationRunner

    w = make_walk(2, seed=8)
    deg = 180 / math.pi
    frames = [SensorFrame(t=float(w.t[i]), gyro=w.gyro[i].tolist(), accel=w.accel[i].tolist(),
                          range_m=float(w.lidar[i]), lidar_valid=bool(i % 97), knee_deg=float(w.knee[i]) * deg,
                          knee_vel_dps=1.0, ankle_deg=float(w.ankle[i]) * deg, ankle_vel_dps=2.0,
                          force_n=[0.0, 0.0, float(w.fz[i])]) for i in range(w.t.size)]
    ref = EstimationRunner(Config({"ekf.kernel": "reference"}))
    got = EstimationRunner(Config())
    for lo in range(0, len(frames), 10):
        batch = frames[lo:lo + 10] + frames[lo:lo + 1]             # a repeated (stale) frame is dropped by both
        want = [ref.on_frame(f) for f in batch]
        have = got.on_frames(batch)
        want = [m for m in want if m is not None]
        assert len(have) == len(want)
        for (m, diverged, steps), r in zip(have, want):
            assert (m.t, m.phase, m.lidar_used, m.knee_vel_dps) == (r.t, r.phase, r.lidar_used, r.knee_vel_dps)
            for k in ("q", "p", "v", "hip", "toe", "heel", "cov_diag"):
                # a stream: the bound of the stream test (gain ~65 × steps × 1e-12), ~1e-7 here; plus one step
                # of the grid both are published on (issue 25, schemas/resolution.py): two values that close
                # may round to neighbouring grid points
                b = np.abs(np.asarray(getattr(r, k), float))
                step = (10.0 ** (1 - res("est_cov").sig) * float(b.max()) if k == "cov_diag"
                        else res(GRID[k]).step)
                _close(getattr(m, k), getattr(r, k), 100 * len(frames) * 1e-12 + step, k)
    assert got.stale_dropped == ref.stale_dropped > 0
    assert got.ekf.counters == ref.ekf.counters
