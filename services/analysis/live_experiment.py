"""The paper's protocol in the live lab, in real time: ``swingsafe experiment --live``.

What a clinic session does, with every service as its own process over Zenoh (``swingsafe up``
as a child, :class:`services.lab.child.LabChild`, so nothing outlives this command):

1. a minimum-jerk training walk of ``train_minutes`` (no elicitation), recorded by the recorder
   service;
2. the hip predictor trained on it (on the rig's truth, as in the batch protocol);
3. one trial of ``minutes`` with trip elicitation on every swing and the controller drawn per
   swing (``ab``), with the new model, recorded by the recorder service (with the dashboard
   running, nobody watching);
4. the ``analyze`` summary of the trial, plus ``live``: the health of the live path, read from
   the trial recording itself (the services' heartbeats, the plans and the recorder's receive
   times; ``recorder.log_time`` is ``wall``):

   * ``plan_status``: the reactive swings' plan statuses; ``good_fraction``: ok + soft + reused;
   * ``stale_pose`` plans, and ``deadline_misses``: a reactive swing's cycle skipped (two plans
     more than 1.5 planner periods apart in rig time), a cycle longer than its period, a
     stale-pose plan, or a rig tick without a fresh plan (the rig's own fallback);
   * ``estimator``: the largest input backlog a heartbeat showed (batches of 10 frames) and the
     EKF step p50 / p99; ``estimation_hop_ms``: a sensor batch received by the recorder → the
     estimate batch of the same tick received by it (p50 / p99);
   * ``loop_ms``: the sensor batch of a plan's tick → that plan, both at the recorder (p50 / p99);
   * ``cpu_percent``: each service's CPU over the trial, % of one core (from ``/proc``).
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from services.common.errors import UserError

GOOD = ("ok", "soft", "reused")
ALL_SERVICES = "acquisition,estimation,prediction,planning,recorder,dashboard"      # what ``up`` starts


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _walk(state: Path, minutes: float, sets: list[str], services: str | None, progress: bool) -> dict[str, float]:
    """One live session of ``minutes`` after the lab is ready; returns each service's CPU % over it."""
    from services.lab.child import LabChild
    from services.lab.supervisor import cpu_seconds as _cpu_s, descendants

    want = set((services or ALL_SERVICES).split(","))
    with LabChild(state, services=services, port=_free_port(), router_port=_free_port(), sets=sets,
                  max_s=minutes * 60 + 900) as lab:
        # the dashboard is announced first; the control services start once a GP model is ready
        deadline = time.monotonic() + 300
        kids = _named_children(lab.pid, descendants)
        while not want <= set(kids) and time.monotonic() < deadline:
            if lab.proc.poll() is not None:
                raise UserError(f"the live lab stopped early (exit {lab.proc.returncode}); its output ends:\n"
                                f"{lab.output()}")
            time.sleep(0.5)
            kids = _named_children(lab.pid, descendants)
        if not want <= set(kids):
            raise UserError(f"the live lab did not start {', '.join(sorted(want - set(kids)))} within 300 s; "
                            f"its output ends:\n{lab.output()}")
        time.sleep(2.0)                 # the services' first heartbeats and subscriptions
        c0 = {n: _cpu_s(p) for n, p in kids.items()}
        t0 = time.monotonic()
        t_end = t0 + minutes * 60
        bar = None
        if progress and sys.stderr.isatty():
            from tqdm import tqdm
            bar = tqdm(total=round(minutes * 60), unit="s", file=sys.stderr, leave=False, dynamic_ncols=True)
        try:
            while time.monotonic() < t_end:
                if lab.proc.poll() is not None:
                    raise UserError(f"the live lab stopped early (exit {lab.proc.returncode}); its output ends:\n"
                                    f"{lab.output()}")
                time.sleep(1.0)
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
        took = time.monotonic() - t0
        cpu = {}
        for n, p in kids.items():
            c1 = _cpu_s(p)
            if c0.get(n) is not None and c1 is not None:
                cpu[n] = round(100.0 * (c1 - c0[n]) / took, 1)
    return cpu


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _named_children(pid: int, descendants) -> dict[str, int]:
    """service name → pid of the lab's children (``… service NAME``, the router)."""
    out = {}
    for p in descendants(pid):
        try:
            argv = Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        if "service" in args and args.index("service") + 1 < len(args):
            out[args[args.index("service") + 1]] = p
        elif any(a.endswith("services.lab.router") for a in args):
            out["router"] = p
    out["lab"] = pid
    return out


def _stats(xs) -> dict:
    a = np.asarray([x for x in xs if math.isfinite(x)], float)
    if not a.size:
        return {"n": 0}
    return {"p50": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3), "n": int(a.size)}


def live_health(path: str | Path, period_s: float = 0.01) -> dict:
    """The live path's health over one recording (see the module docstring)."""
    from services.common import mcap_io

    sensors_at: dict[float, int] = {}        # newest frame t of a sensors/batch → recorder receive ns
    est_at: dict[float, int] = {}
    plans = []
    status: dict[str, list] = {}
    for _rig, name, msg, lt in mcap_io.read_messages(path, samples=False, topics=[
            "sensors/batch", "estimate/batch", "plan/trajectory", "status/*"]):
        if name == "sensors/batch":
            sensors_at.setdefault(round(msg.t, 6), lt)
        elif name == "estimate/batch":
            est_at.setdefault(round(msg.t, 6), lt)
        elif name == "plan/trajectory":
            plans.append((msg, lt))
        elif name.startswith("status/") and hasattr(msg, "counters"):
            status.setdefault(msg.service, []).append(msg)
    reactive = [(p, lt) for p, lt in plans if p.controller == "reactive" and p.status != "minjerk"]
    statuses: dict[str, int] = {}
    for p, _ in reactive:
        statuses[p.status] = statuses.get(p.status, 0) + 1
    gaps = solve = 0
    for (a, _), (b, _) in zip(reactive, reactive[1:]):
        if a.swing == b.swing and b.t - a.t > 1.5 * period_s + 1e-6:
            gaps += 1
    solve = sum(1 for p, _ in reactive if p.solve_ms > 1e3 * period_s)

    def counter(svc: str, key: str) -> list[float]:
        return [float(s.counters[key]) for s in status.get(svc, []) if key in s.counters]

    def delta(svc: str, key: str) -> float:
        v = counter(svc, key)
        return v[-1] - v[0] if len(v) >= 2 else 0.0

    rig_fallbacks = delta("acquisition", "fallbacks")
    stale = statuses.get("stale_pose", 0)
    n = len(reactive)
    est_hop = [(est_at[t] - lt) / 1e6 for t, lt in sensors_at.items() if t in est_at]
    loop = [(lt - sensors_at[round(p.sensor_t, 6)]) / 1e6 for p, lt in reactive
            if round(p.sensor_t, 6) in sensors_at]
    ekf50, ekf99 = counter("estimation", "step_us_p50"), counter("estimation", "step_us_p99")
    return {
        "reactive_plans": n, "plan_status": statuses,
        "good_fraction": round(sum(statuses.get(s, 0) for s in GOOD) / n, 4) if n else None,
        "stale_pose": stale,
        "deadline_misses": {"gap": gaps, "solve_over_period": solve, "stale_pose": stale,
                            "rig_fallbacks": int(rig_fallbacks),
                            "total": int(gaps + stale + rig_fallbacks),
                            "fraction_of_cycles": round((gaps + stale + rig_fallbacks) / n, 5) if n else None},
        "estimator": {"backlog_max_batches": max(counter("estimation", "backlog"), default=0.0),
                      "step_us_p50": round(float(np.median(ekf50)), 1) if ekf50 else None,
                      "step_us_p99_max": round(max(ekf99), 1) if ekf99 else None},
        "rig_overruns": int(delta("acquisition", "overruns")),
        "estimation_hop_ms": _stats(est_hop),
        "loop_ms": _stats(loop),
        "planner_cycle_ms": _stats([p.solve_ms for p, _ in reactive if p.status in GOOD]),
    }


def live_experiment(cfg, out_dir: str | Path, *, minutes: float = 3.0, train_minutes: float = 1.0, seed: int = 0,
                    user_gait: str | None = None, progress: bool = True, say=_say) -> dict:
    """Run the protocol live (see the module docstring); writes DIR/summary.json and returns it."""
    from services.analysis.protocol import fit_gp
    from services.analysis.analyze_cmd import analyze_files

    if not (minutes > 0 and train_minutes > 0):
        raise UserError(f"--minutes {minutes}, --train-minutes {train_minutes}: both must be positive")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    state = out / "lab"
    common = [f"rig.seed={seed}", "recorder.autostart=true"]
    if user_gait:
        common.append(f"gait.user_gait_csv={Path(user_gait).resolve()}")
    training, trial, model = out / "training.mcap", out / "trial.mcap", out / "gp-model.npz"
    timing = {}
    t = time.perf_counter()
    say(f"1/4 training walk: {train_minutes:g} min of minimum jerk, live → {training}")
    cpu_training = _walk(state, train_minutes, common + ["rig.controller=minjerk", "trip.enabled=false",
                                                         f"recorder.out={training}"],
                         "acquisition,estimation,planning,recorder", progress)
    timing["training_s"] = time.perf_counter() - t
    t = time.perf_counter()
    say("2/4 training the hip predictor")
    # on the rig's truth, as the batch protocol does (its training walk runs no estimator): the swings
    # the GP learns are the user's, not an estimator's start-up transient
    tcfg = cfg.copy()
    tcfg.set("gp.pose_source", "truth")
    gp = fit_gp(tcfg, [training], model)
    timing["gp_s"] = time.perf_counter() - t
    t = time.perf_counter()
    say(f"3/4 trial: {minutes:g} min, ab, trip elicitation on every swing, live → {trial}")
    cpu = _walk(state, minutes, common + ["rig.controller=ab", "trip.enabled=true", f"lab.gp_model={model}",
                                          f"recorder.out={trial}"], None, progress)
    timing["trial_s"] = time.perf_counter() - t
    t = time.perf_counter()
    say("4/4 analysis")
    doc = analyze_files([trial], cfg, progress=False)
    doc["live"] = live_health(trial, 1.0 / float(cfg["planner.rate_hz"]))
    doc["live"]["cpu_percent"] = cpu
    doc["live"]["cpu_percent_training"] = cpu_training
    doc["live"]["control_path_cpu_percent"] = round(sum(
        v for k, v in cpu.items() if k in ("router", "acquisition", "estimation", "prediction", "planning")), 1)
    doc["live"]["lab_cpu_percent"] = round(sum(cpu.values()), 1)
    timing["analysis_s"] = time.perf_counter() - t
    doc["experiment"] = {"live": True, "seed": seed, "user_gait": str(user_gait) if user_gait else "default",
                         "training_min": train_minutes, "trial_min": minutes, "gp": gp,
                         "recordings": [training.name, trial.name], "timing_s": {k: round(v, 1) for k, v in timing.items()}}
    (out / "summary.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    say(f"done: {out / 'summary.json'}")
    return doc


def format_live(doc: dict) -> str:
    """The live health lines printed after the analyze table."""
    lv = doc.get("live", {})
    dm = lv.get("deadline_misses", {})
    est = lv.get("estimator", {})
    return "\n".join([
        f"live: {lv.get('reactive_plans', 0)} reactive-swing plans, {100 * (lv.get('good_fraction') or 0):.2f}% "
        f"ok/soft/reused, {lv.get('stale_pose', 0)} stale-pose",
        f"live: deadline misses {dm.get('total', 0)} ({100 * (dm.get('fraction_of_cycles') or 0):.3f}% of cycles: "
        f"{dm.get('gap', 0)} skipped cycles, {dm.get('stale_pose', 0)} stale poses, "
        f"{dm.get('rig_fallbacks', 0)} rig fallbacks); cycles over their period {dm.get('solve_over_period', 0)}",
        f"live: estimator backlog max {est.get('backlog_max_batches', 0):g} batches, EKF step p50 "
        f"{est.get('step_us_p50')} µs; estimation hop {lv.get('estimation_hop_ms', {})}; loop {lv.get('loop_ms', {})}",
        f"live: CPU % of one core: control path {lv.get('control_path_cpu_percent')}, whole lab "
        f"{lv.get('lab_cpu_percent')} ({lv.get('cpu_percent')})",
    ])
