"""Acquisition timings: the rig's 1 kHz step, the whole acquisition tick, and `simulate`.

``run(quick)`` returns medians and p99s in µs per simulated millisecond and
realtime factors (simulated time / wall time, and / CPU time — the CPU figure
is the one to compare across runs on a shared machine).

* ``rig_step``: RigSimulator.step with a minimum-jerk command (pybullet swing
  dynamics, stance chain, contact checks);
* ``tick``: the acquisition node's tick (rig + sensors + messages) with the
  planning node in lockstep (the "rig + minimum jerk alone" pipeline), no recording;
* ``simulate``: the same with every message written to an MCAP file.
"""
from __future__ import annotations

import math
import os
import tempfile
import time

import numpy as np


def _stats(prefix: str, per_step_s: list[float], sim_s: float, wall_s: float, cpu_s: float) -> dict:
    us = np.asarray(per_step_s) * 1e6
    return {f"{prefix}_median_us": round(float(np.median(us)), 1), f"{prefix}_p99_us": round(float(np.percentile(us, 99)), 1),
            f"{prefix}_realtime_factor": round(sim_s / wall_s, 2), f"{prefix}_realtime_factor_cpu": round(sim_s / cpu_s, 2)}


def run(quick: bool = False) -> dict:
    from services.acquisition.node import build_rig
    from services.common.config import Config
    from services.planning.minjerk import MinJerkPlanner

    sim_s = 5.0 if quick else 30.0
    out: dict = {}
    cfg = Config()
    cfg.update({"rig.seed": 1})
    rig = build_rig(cfg)
    mj = MinJerkPlanner()
    plan = {"swing": -1}

    def command(st):
        if plan["swing"] != rig.swing_index:
            p = mj.plan(mj.swing_duration(rig.last_stance_s), rig.knee, rig.knee_vel, rig.ankle, rig.ankle_vel)
            g = np.arange(0, 1.5, 1e-3)
            plan.update(swing=rig.swing_index, a=(p.knee.eval(g), p.knee.eval(g, 1), p.ankle.eval(g), p.ankle.eval(g, 1)))
        i = min(int(round(st * 1e3)), 1499)
        a = plan["a"]
        return a[0][i], a[1][i], a[2][i], a[3][i]

    n = int(sim_s * 1000)
    per = []
    w0, c0 = time.perf_counter(), time.process_time()
    for _ in range(n):
        t = time.perf_counter()
        rig.step(command)
        per.append(time.perf_counter() - t)
    out.update(_stats("rig_step", per, sim_s, time.perf_counter() - w0, time.process_time() - c0))
    rig.close()

    from services.acquisition.simulate_cmd import _node_classes, simulate
    from services.common.lockstep import run_batch

    classes, _ = _node_classes("minjerk")
    per, last = [], [time.perf_counter()]

    def until(nodes):
        now = time.perf_counter()
        per.append(now - last[0])
        last[0] = now
        return nodes[0].sim.t >= sim_s - 1e-9

    w0, c0 = time.perf_counter(), time.process_time()
    run_batch(classes, cfg, until=until)
    out.update(_stats("tick", per[1:], sim_s, time.perf_counter() - w0, time.process_time() - c0))

    with tempfile.TemporaryDirectory() as d:
        w0, c0 = time.perf_counter(), time.process_time()
        s = simulate(cfg, sim_s / 60.0, os.path.join(d, "b.mcap"), progress=False)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    out["simulate_realtime_factor"] = round(sim_s / wall, 2)
    out["simulate_realtime_factor_cpu"] = round(sim_s / cpu, 2)
    out["simulate_messages_per_sim_s"] = round(sum(s["published"].values()) / sim_s, 1)
    out["sim_s"] = sim_s
    out["load_average_1min"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else math.nan
    return out


if __name__ == "__main__":
    import json
    print(json.dumps(run(quick=True), indent=2))
