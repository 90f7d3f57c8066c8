"""Prediction timings: forecast cost (p50/p99), service cost per forecast, training time at ~100k samples,
and the eval-gp table on synthetic held-out swings.

All data are synthetic (:mod:`services.prediction.synth`), seeded.  Timings are
wall-clock on whatever else the machine is doing; the figures say median and p99.
"""
from __future__ import annotations

import gc
import time

import numpy as np

from services.common.config import Config
from services.prediction.evaluate import evaluate
from services.prediction.hip_predictor import HipPredictor
from services.prediction.scheduler import ForecastScheduler, SchedulerParams
from services.prediction.synth import synthetic_swings


def _stats(name: str, wall_cpu: tuple[np.ndarray, np.ndarray]) -> dict:
    """Wall-clock and thread-CPU percentiles: on a shared machine the wall p99 is mostly preemption,
    the CPU p99 is what the code costs."""
    out = {}
    for kind, us in zip(("", "_cpu"), wall_cpu):
        out[f"{name}{kind}_p50_us"] = round(float(np.median(us)), 1)
        out[f"{name}{kind}_p99_us"] = round(float(np.percentile(us, 99)), 1)
    return out


def _no_gc(fn):
    """Time without the cyclic garbage collector: its pauses are the process's, not the forecast's."""
    def run(*a, **k):
        was = gc.isenabled()
        gc.collect()
        gc.disable()
        try:
            return fn(*a, **k)
        finally:
            if was:
                gc.enable()
    return run


@_no_gc
def _time_forecasts(pred: HipPredictor, n: int, n_cond: int, n_future: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    wall = np.empty(n)
    cpu = np.empty(n)
    for i in range(n):
        now = rng.uniform(0.1, 0.35)
        tc = now - 0.01 * np.arange(n_cond - 1, -1, -1)
        a = 0.1 + 0.01 * rng.standard_normal(n_cond)
        h = 0.88 + 0.005 * rng.standard_normal(n_cond)
        tf = np.linspace(now + 0.01, 0.42, n_future)
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        pred.forecast(tc, a, h, tf)
        wall[i] = time.perf_counter_ns() - t0
        cpu[i] = time.thread_time_ns() - c0
    return wall / 1e3, cpu / 1e3


@_no_gc
def _time_scheduler(pred: HipPredictor, n_swings: int):
    """The service's per-forecast work (buffering, horizon, forecast, notes) without the bus."""

    sched = ForecastScheduler(pred, SchedulerParams(), lambda prev: 0.42)
    wall, cpu = [], []
    t = 10.0
    for s, (st, a, h) in enumerate(synthetic_swings(n_swings, 4242, rate_hz=1000)):
        sched.event("heel_strike", t - 0.7, s)
        sched.event("toe_off", t, s + 1)
        for i in range(st.size):
            c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
            o = sched.pose(t + st[i], a[i], h[i])
            if o is not None:
                o.to_message()
                wall.append(time.perf_counter_ns() - t0)
                cpu.append(time.thread_time_ns() - c0)
        t += st[-1] + 0.75
    return np.asarray(wall) / 1e3, np.asarray(cpu) / 1e3


def run(quick: bool) -> dict:
    res: dict = {}
    # training: 200 swings at 1.1 kHz ≈ 100k samples (quick: 20 swings at 500 Hz)
    n_sw, rate = (20, 500.0) if quick else (200, 1100.0)
    train = synthetic_swings(n_sw // 2, 1, rate_hz=rate) + synthetic_swings(n_sw - n_sw // 2, 2, rate_hz=rate, trip=True)
    cfg = Config()
    t0, c0 = time.perf_counter(), time.process_time()
    pred = HipPredictor.fit(train, n_inducing=cfg["gp.n_inducing"], max_opt_points=cfg["gp.max_opt_points"] or None,
                            seed=cfg["gp.seed"], maxiter=cfg["gp.maxiter"])
    res["train_swings"] = n_sw
    res["train_samples"] = int(pred.info["samples"])
    res["train_s"] = round(time.perf_counter() - t0, 2)
    res["train_cpu_s"] = round(time.process_time() - c0, 2)   # process CPU (BLAS threads included)
    res["train_max_opt_points"] = cfg["gp.max_opt_points"]
    res["n_inducing"] = pred.n_inducing
    # forecast cost: 10 conditioning samples, 20 horizon samples, both outputs
    n = 500 if quick else 5000
    _time_forecasts(pred, 50, 10, 20)  # warm-up
    res.update(_stats("forecast", _time_forecasts(pred, n, 10, 20)))
    res.update(_stats("forecast_1cond", _time_forecasts(pred, n // 5, 1, 20, seed=1)))
    res.update(_stats("forecast_40future", _time_forecasts(pred, n // 5, 10, 40, seed=2)))
    res.update(_stats("service_forecast", _time_scheduler(pred, 3 if quick else 20)))
    # the eval-gp table on held-out seeds (normal and trip-elicitation swings), RMSE deg / mm
    test = synthetic_swings(10 if quick else 40, 990) + synthetic_swings(10 if quick else 40, 991, trip=True)
    flags = [False] * (len(test) // 2) + [True] * (len(test) // 2)
    rep = evaluate(pred, test, (0.05, 0.1, 0.2), trip_flags=flags)
    for g in ("trip", "normal"):
        for out_name, r in rep["groups"][g].items():
            for hms, row in r.items():
                for m in ("conditioned", "unconditioned", "hold"):
                    res[f"eval_{g}_{out_name}_{hms}ms_{m}"] = round(row[m], 3)
    return res
