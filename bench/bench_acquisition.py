"""Acquisition timings: the rig's 1 kHz step, and the "rig + minimum jerk" pipeline with and without MCAP.

``run(quick)`` returns, per variant, the median and p99 of the per-step cost (µs of wall and of CPU
per simulated millisecond) and the speed in simulated seconds per wall second and per CPU second
(``x_wall``, ``x_cpu``; the CPU figure is the one to compare on a shared machine):

* ``rig_step``: RigSimulator.step with a minimum-jerk command (pybullet swing dynamics, stance
  chain, contact checks), alone;
* ``pipeline``: the acquisition node (rig + sensors + messages) and the planning node in lockstep
  (:func:`~services.common.lockstep.run_batch`), nothing recorded;
* ``simulate``: the same through ``simulate`` (every message written to an MCAP file), i.e.
  ``swingsafe simulate --controller minjerk --trip-elicitation``.

The two pipeline variants run interleaved (``reps`` rounds of each, same seed, so the same
simulated walk) so that load on the machine hits both alike.  ``mcap_cpu_us_per_sim_ms`` is the
difference of their mean CPU cost; ``recording_mb_per_sim_min`` the file size.
"""
from __future__ import annotations

import math
import os
import tempfile
import time

import numpy as np


def _stats(prefix: str, wall: list[float], cpu: list[float], sim_s: float) -> dict:
    w, c = np.asarray(wall) * 1e6, np.asarray(cpu) * 1e6
    return {f"{prefix}_median_us": round(float(np.median(w)), 1), f"{prefix}_p99_us": round(float(np.percentile(w, 99)), 1),
            f"{prefix}_cpu_median_us": round(float(np.median(c)), 1),
            f"{prefix}_cpu_p99_us": round(float(np.percentile(c, 99)), 1),
            f"{prefix}_x_wall": round(sim_s / float(np.sum(wall)), 2), f"{prefix}_x_cpu": round(sim_s / float(np.sum(cpu)), 2)}


class _Steps:
    """Wall and CPU time of each lockstep step (from one on_step call to the next; set-up excluded)."""

    def __init__(self):
        self.wall, self.cpu = [], []
        self.last = None

    def __call__(self, _nodes) -> None:
        now = (time.perf_counter(), time.process_time())
        if self.last is not None:
            self.wall.append(now[0] - self.last[0])
            self.cpu.append(now[1] - self.last[1])
        self.last = now

    def fresh(self) -> "_Steps":
        """A new run: its first step (node set-up, file creation) only starts the clock."""
        self.last = None
        return self


def _cfg():
    from services.common.config import Config

    cfg = Config()
    cfg.update({"rig.seed": 1, "rig.controller": "minjerk", "trip.enabled": True})
    return cfg


def _rig_step(sim_s: float) -> dict:
    from services.acquisition.node import build_rig
    from services.planning.minjerk import MinJerkPlanner

    rig = build_rig(_cfg())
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

    wall, cpu = [], []
    for _ in range(int(sim_s * 1000)):
        w, c = time.perf_counter(), time.process_time()
        rig.step(command)
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    rig.close()
    return _stats("rig_step", wall, cpu, sim_s)


def run(quick: bool = False) -> dict:
    from services.acquisition.simulate_cmd import _node_classes, simulate
    from services.common.lockstep import run_batch

    sim_s, reps = (4.0, 2) if quick else (20.0, 3)
    out: dict = {"sim_s_per_variant": sim_s * reps}
    out.update(_rig_step(sim_s))
    classes, _ = _node_classes("minjerk")
    plain, rec = _Steps(), _Steps()
    size = msgs = 0
    with tempfile.TemporaryDirectory() as d:
        for r in range(reps):
            run_batch(classes, _cfg(), until=lambda ns: ns[0].sim.t >= sim_s - 1e-9, on_step=plain.fresh())
            path = os.path.join(d, f"b{r}.mcap")
            s = simulate(_cfg(), sim_s / 60.0, path, progress=False, on_step=rec.fresh())
            size, msgs = os.path.getsize(path), sum(s["published"].values())
    total = sim_s * reps
    out.update(_stats("pipeline", plain.wall, plain.cpu, total))
    out.update(_stats("simulate", rec.wall, rec.cpu, total))
    out["mcap_cpu_us_per_sim_ms"] = round((sum(rec.cpu) - sum(plain.cpu)) / (total * 1000) * 1e6, 1)
    out["rig_messages_per_sim_s"] = round(msgs / sim_s, 1)
    out["recording_mb_per_sim_min"] = round(size / 1e6 * 60.0 / sim_s, 2)
    out["load_average_1min"] = round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else math.nan
    return out


if __name__ == "__main__":
    import json
    print(json.dumps(run(quick=True), indent=2))
