"""The paper's protocol (II-D) as a library: :func:`experiment`, which ``swingsafe experiment`` and the tests call.

Batch mode, deterministic for a seed:

1. a minimum-jerk training walk (``analysis.experiment.training_min``, default 3 min, no elicitation), with
   the baseline tuned to the user (``gait_fit``); lengthened (up to ``training_max_factor`` ×) while fewer
   than ``min_clean_swings`` of its swings are untripped, and a shortfall reported with its reason (issue 22);
2. the hip predictor is trained on it (``train-gp``; tripped swings left out);
3. with a user-gait CSV (``analysis.experiment.calibrate_depth``): the elicitation depth chosen for this user
   so that the baseline trips on 40–50 % of elicited swings
   (:func:`services.acquisition.calibrate_trips.calibrate_depth`); summary ``elicitation``; then
   ``analysis.experiment.trials`` (10) trials of ``analysis.experiment.trial_min`` (1 min) with trip
   elicitation on every swing and the controller drawn at random per swing (``ab``);
4. analysis of the trial recordings → ``DIR/summary.json`` (the ``analyze --json`` keys plus a
   ``paper`` block with the paper's figures beside ours), ``DIR/report.html``, ``DIR/figures/``.

Seeds: the training walk uses ``seed``, trial *i* (1-based) uses ``seed · 1000 + i``.
An optional normal-walking session (``analysis.experiment.normal_min`` > 0; ``ab``, no elicitation)
feeds the "normal" column of Fig. 5; it is not part of the metrics.

Speed: the trials (and the normal session) run in ``analysis.experiment.workers`` processes; each
worker also loads its recording for the analysis and, for the trials the analysis re-estimates
(``analysis.reestimate_max_recordings``), runs the no-LIDAR EKF, so that the costliest part of the
analysis overlaps the other trials.  Results are kept by trial index: the summary does not depend on
which worker finished first, and equals ``analyze`` of the trial files.  ``summary.json`` carries
``experiment.timing_s`` and ``experiment.cpu_s`` (wall and CPU seconds per stage, CPU including the
workers), ``experiment.analysis_timing_s`` and ``experiment.trial_timing_s`` (per worker job).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Callable

PAPER = {
    "source": "Thatte et al., trip-avoidance paper III and NOTES.md (thesis)",
    "trials": 10, "trial_minutes": 1.0,
    "minjerk_trips": 109, "reactive_trips": 35, "trip_reduction": 0.68,
    "counterfactual_trip_rate": {"minjerk": 0.22, "reactive": 0.05},
    "heel_toe_rmse_mm": 18.6, "heel_toe_rmse_mm_no_lidar": 46.7,
    "target_landing_knee_deg": 2.0,
}


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def simulate_session(cfg, minutes: float, out: Path, progress: bool) -> dict:
    from services.acquisition.simulate_cmd import simulate

    return simulate(cfg, minutes, out, progress=progress)


def _overrides(cfg) -> dict:
    """The values that differ from the defaults (what a worker needs to rebuild the configuration)."""
    reg = cfg._reg
    return {k: v for k, v in cfg.as_dict().items() if k in reg and v != reg[k].default}


def _config(values: dict):
    from services.common.config import Config, registry

    reg = registry()   # a worker's registry may lack keys other commands add at import (lab.*)
    return Config({k: v for k, v in values.items() if k in reg})


_PROGRESS = None   # a worker's queue to the parent's progress bar (one item per simulated second)


def _init_worker(q) -> None:
    global _PROGRESS
    _PROGRESS = q


def _tick() -> None:
    _PROGRESS.put(1)


def _trial_worker(values: dict, minutes: float, out: str, base_values: dict | None = None,
                  estimate: bool = False) -> dict:
    """One trial in a worker process (spawned: a fresh interpreter, so pybullet state is never shared).

    With ``base_values`` the worker also loads the recording as an analysis Session, and with
    ``estimate`` computes its estimation figures (the offline no-LIDAR EKF), so that this work runs in
    parallel with the other trials instead of serially in the analysis stage.  Both are exactly what
    the analysis would compute from the file.
    """
    import logging

    logging.getLogger("swingsafe").setLevel(logging.ERROR)
    timing: dict[str, float] = {}
    w0, c0 = time.perf_counter(), time.process_time()
    from services.acquisition.simulate_cmd import simulate

    summary = simulate(_config(values), minutes, Path(out), progress=False,
                       on_second=_tick if _PROGRESS is not None else None)
    timing.update(simulate_wall_s=time.perf_counter() - w0, simulate_cpu_s=time.process_time() - c0)
    res: dict[str, Any] = {"summary": summary, "session": None, "estimate": None, "estimate_error": ""}
    if base_values is not None:
        from services.analysis.session import Session

        w0, c0 = time.perf_counter(), time.process_time()
        res["session"] = Session.load(out)
        timing.update(load_wall_s=time.perf_counter() - w0, load_cpu_s=time.process_time() - c0)
        if estimate and res["session"].has_truth:
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                from services.analysis import estimation_adapter
                from services.estimation import offline

                base = _config(base_values)
                res["estimate"] = estimation_adapter.session_estimation(
                    offline, out, base, no_lidar=bool(base["analysis.reestimate"]), name=res["session"].name)
            except Exception as e:  # noqa: BLE001 - the analysis stage tries again and reports the failure
                res["estimate_error"] = f"{type(e).__name__}: {e}"[:300]
            timing.update(estimate_wall_s=time.perf_counter() - w0, estimate_cpu_s=time.process_time() - c0)
    res["timing"] = {k: round(v, 3) for k, v in timing.items()}
    return res


def fit_gp(cfg, recordings: list[Path], out: Path) -> dict:
    """The hip predictor fitted on ``recordings`` and saved to ``out``; the fit's summary."""
    from services.prediction.train_cmd import train

    return train([str(r) for r in recordings], out, cfg)


class _Clock(tuple):
    """(wall s, CPU s) — CPU of this process plus its finished child processes (the trial workers)."""

    @classmethod
    def now(cls) -> "_Clock":
        import resource

        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        return cls((time.perf_counter(), time.process_time() + ch.ru_utime + ch.ru_stime))

    def __sub__(self, other) -> "_Clock":
        return _Clock((self[0] - other[0], self[1] - other[1]))


def paper_block(doc: dict[str, Any]) -> dict[str, Any]:
    """The paper's figures with ours beside them."""
    mj, re = doc.get("minjerk", {}), doc.get("reactive", {})
    est = doc.get("estimation", {})
    rows = [
        ("trips, minimum jerk (10 × 1 min)", PAPER["minjerk_trips"], mj.get("trips")),
        ("trips, proposed", PAPER["reactive_trips"], re.get("trips")),
        ("trip reduction", PAPER["trip_reduction"], doc.get("trip_reduction")),
        ("counterfactual trip rate, minimum jerk", PAPER["counterfactual_trip_rate"]["minjerk"],
         mj.get("counterfactual_trip_rate")),
        ("counterfactual trip rate, proposed", PAPER["counterfactual_trip_rate"]["reactive"],
         re.get("counterfactual_trip_rate")),
        ("heel/toe RMSE with LIDAR, mm", PAPER["heel_toe_rmse_mm"], est.get("heel_toe_rmse_mm")),
        ("heel/toe RMSE without LIDAR, mm", PAPER["heel_toe_rmse_mm_no_lidar"], est.get("heel_toe_rmse_mm_no_lidar")),
    ]
    return {**PAPER, "comparison": [{"quantity": q, "paper": p, "swingsafe": s} for q, p, s in rows]}


def _lengthen_training(base, c, summary: dict, first: Path, simulate, progress: bool, say, seed: int) -> dict:
    """Issue 22, item 5: enough clean (untripped) swings for the GP, or a reason why not -- never silently."""
    need = int(base["analysis.experiment.min_clean_swings"])
    step = float(base["analysis.experiment.training_min"])
    most = step * float(base["analysis.experiment.training_max_factor"])
    recs, walked = [first], step
    swings, tripped = summary.get("swings"), summary.get("tripped_swings")
    if swings is None or tripped is None:      # a stand-in simulate that does not count swings
        return {"recordings": [str(first)], "minutes": walked, "lengthened": False, "note": "swings not counted"}
    while swings - tripped < need and walked < most - 1e-9:
        more = min(step, most - walked)
        p = first.with_name(f"training_{len(recs) + 1:02d}.mcap")
        say(f"    only {swings - tripped} clean training swings (the GP needs {need}): walking {more:g} min more")
        cc = c.copy()
        cc.set("rig.seed", seed * 1000 + 900 + len(recs))
        r = simulate(cc, more, p, progress)
        recs.append(p)
        walked += more
        swings, tripped = swings + r.get("swings", 0), tripped + r.get("tripped_swings", 0)
    note = ""
    if swings - tripped < need:
        why = (f"the baseline tripped on {tripped} of {swings} swings without elicitation" if tripped > 0.02 * max(swings, 1)
               else f"{walked:g} min give {swings} swings at this cadence")
        note = (f"only {swings - tripped} clean training swings after {walked:g} min (the limit: "
                f"{base['analysis.experiment.training_max_factor']:g} × training_min); the GP wants {need}: {why}")
        say(f"    warning: {note}")
    return {"recordings": [str(p) for p in recs], "minutes": walked, "swings": swings, "tripped_swings": tripped,
            "clean_swings": swings - tripped, "min_clean_swings": need, "lengthened": len(recs) > 1, "note": note}


def _calibrate_elicitation(base, user_gait, seed: int, say) -> dict:
    """Issue 22, item 3: the depth at which this user's baseline trips on 40–50 % of elicited swings; set in ``base``."""
    mode = base["analysis.experiment.calibrate_depth"]
    depth = {"depth_mean_m": float(base["trip.depth_mean_m"]), "depth_sd_m": float(base["trip.depth_sd_m"])}
    if not (mode == "on" or (mode == "auto" and user_gait)):
        return {"calibrated": False, **depth, "note": f"calibrate_depth={mode}: the configured depth"}
    from services.acquisition.calibrate_trips import apply_depth, calibrate_depth

    say(f"    calibrating the elicitation depth for this user: target 40–50% of elicited baseline swings tripped")
    cal = calibrate_depth(base, float(base["analysis.experiment.calibrate_min"]), seed=seed * 1000 + 500,
                          say=say)
    apply_depth(base, cal)
    say(f"    elicitation depth {1000 * cal['depth_mean_m']:.1f} ± {1000 * cal['depth_sd_m']:.1f} mm: the baseline "
        f"tripped on {100 * cal['baseline_trip_rate']:.0f}% of {cal['swings']} elicited swings"
        + (f" (warning: {cal['note']})" if cal["note"] else ""))
    return {"calibrated": True, **cal}


def experiment(cfg, out_dir: str | Path, *, seed: int = 0, user_gait: str | None = None, progress: bool = True,
               say: Callable[[str], None] = _say, simulate: Callable | None = None,
               train_gp: Callable | None = None) -> dict[str, Any]:
    """Run the protocol; returns the summary (also written to ``out_dir/summary.json``)."""
    from services.analysis import metrics, plots
    from services.analysis import report as rep
    from services.analysis.analyze_cmd import clean, load_sessions

    simulate = simulate or simulate_session
    train_gp = train_gp or fit_gp
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = cfg.copy()
    if user_gait:
        from services.acquisition.user_gait_csv import load_user_gait_csv

        load_user_gait_csv(user_gait)   # refuse a bad file before anything runs
        base.set("gait.user_gait_csv", str(user_gait))
        from services.acquisition.gait_fit import apply_fit   # fit the rig to the user; warn if unwalkable (issue 14)
        apply_fit(base, user_gait, say)
    n_trials = int(base["analysis.experiment.trials"])
    timing: dict[str, _Clock] = {}
    runs: dict[str, Any] = {}
    stages = 4
    clock = _Clock.now
    t_all = clock()

    # 1. training walk, minimum jerk
    t = clock()
    c = base.copy()
    c.update({"rig.controller": "minjerk", "trip.enabled": False, "rig.seed": seed})
    training = out / "training.mcap"
    say(f"[1/{stages}] training walk: {base['analysis.experiment.training_min']:g} min, minimum jerk (seed {seed})")
    runs["training"] = simulate(c, float(base["analysis.experiment.training_min"]), training, progress)
    walk = _lengthen_training(base, c, runs["training"], training, simulate, progress, say, seed)
    runs["training_walk"] = walk
    timing["training"] = clock() - t

    # 2. the GP for this user
    t = clock()
    model = out / "gp_model.json"
    recs = [Path(p) for p in walk["recordings"]]
    say(f"[2/{stages}] training the hip predictor on {', '.join(p.name for p in recs)}")
    runs["gp"] = train_gp(c, recs, model)
    timing["train_gp"] = clock() - t

    # 3a. the elicitation depth for this user (issue 22)
    t = clock()
    elicitation = _calibrate_elicitation(base, user_gait, seed, say)
    if elicitation["calibrated"]:
        timing["calibrate_depth"] = clock() - t

    # 3. trip-elicitation trials, controller at random per swing
    t = clock()
    say(f"[3/{stages}] {n_trials} trials × {base['analysis.experiment.trial_min']:g} min, trip elicitation, "
        "controller at random per swing")
    jobs = []
    for i in range(1, n_trials + 1):
        c = base.copy()
        c.update({"rig.controller": "ab", "trip.enabled": True, "rig.seed": seed * 1000 + i,
                  "gp.model_path": str(model)})
        jobs.append((c, out / f"trial_{i:02d}.mcap", float(base["analysis.experiment.trial_min"])))
    trials = [p for _, p, _ in jobs]
    normal = None
    if base["analysis.experiment.normal_min"] > 0:
        c = base.copy()
        c.update({"rig.controller": "ab", "trip.enabled": False, "rig.seed": seed * 1000 + 999,
                  "gp.model_path": str(model)})
        normal = out / "normal.mcap"
        say(f"    and normal walking: {base['analysis.experiment.normal_min']:g} min, controller at random (Fig. 5)")
        jobs.append((c, normal, float(base["analysis.experiment.normal_min"])))
    # the analysis re-estimates (without LIDAR) the first `limit` trials: their workers do it
    limit = int(base["analysis.reestimate_max_recordings"] or 0) or n_trials
    workers = min(int(base["analysis.experiment.workers"]), len(jobs))
    results: list[dict | None] = [None] * len(jobs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(int(60.0 * m + 1e-6) for *_, m in jobs), unit="sim s", file=sys.stderr, desc="trials",
                   dynamic_ncols=True, postfix={"done": f"0/{len(jobs)}"})
    if workers > 1 and simulate is simulate_session:
        # independent trials, each seeded: the same recordings whatever the number of workers; results
        # are kept by trial index, so nothing downstream depends on the order they finish in
        import multiprocessing as mp
        import threading
        from concurrent.futures import ProcessPoolExecutor, as_completed

        ctx = mp.get_context("spawn")
        q = ctx.SimpleQueue() if bar is not None else None
        pump = None
        if q is not None:
            def _pump():   # simulated seconds from the workers → the bar
                while q.get() is not None:
                    bar.update(1)

            pump = threading.Thread(target=_pump, daemon=True)
            pump.start()
        bv = _overrides(base)
        try:
            with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker if q is not None else None,
                                     initargs=(q,) if q is not None else ()) as ex:
                futs = {ex.submit(_trial_worker, _overrides(c), minutes, str(p), bv,
                                  j < limit and p != normal): j for j, (c, p, minutes) in enumerate(jobs)}
                for k, f in enumerate(as_completed(futs), 1):
                    results[futs[f]] = f.result()
                    if bar is not None:
                        bar.set_postfix(done=f"{k}/{len(jobs)}")
        finally:
            if pump is not None:
                q.put(None)
                pump.join(timeout=5.0)
    else:
        for j, (c, p, minutes) in enumerate(jobs):
            results[j] = {"summary": simulate(c, minutes, p, False), "session": None, "estimate": None}
            if bar is not None:
                bar.update(int(60.0 * minutes + 1e-6))
                bar.set_postfix(done=f"{j + 1}/{len(jobs)}")
    if bar is not None:
        bar.close()
    runs["trials"] = [r["summary"] for r in results[:n_trials]]
    if normal is not None:
        runs["normal"] = results[-1]["summary"]
    trial_timing = [{"recording": p.name, **r.get("timing", {})} for (_, p, _), r in zip(jobs, results)]
    timing["trials"] = clock() - t

    # 4. analysis of the trials
    t = clock()
    say(f"[4/{stages}] analysis of {len(trials)} trial recordings")
    sub: dict[str, float] = {}
    w0 = time.perf_counter()
    sessions = [r["session"] if r.get("session") is not None else load_sessions([p])[0]
                for (_, p, _), r in zip(jobs, results)]
    from services.analysis import estimation_adapter

    for (_, p, _), r in zip(jobs, results):
        if r.get("estimate") is not None:
            estimation_adapter.preload(str(p), base, r["estimate"], no_lidar=bool(base["analysis.reestimate"]))
    sub["sessions_s"] = time.perf_counter() - w0
    w0 = time.perf_counter()
    keep: dict = {}
    try:
        doc = metrics.analyze(sessions[:n_trials], base, keep=keep)
    finally:
        estimation_adapter.clear_preloaded()
    sub["metrics_s"] = time.perf_counter() - w0
    w0 = time.perf_counter()
    fig_sessions = sessions
    ctx = plots.Context(fig_sessions, metrics.swing_records(fig_sessions, base), base, keep.get("no_lidar", {}),
                        keep.get("with_lidar", {}))
    drawn = plots.draw_all(ctx, out / "figures")
    sub["figures_s"] = time.perf_counter() - w0
    n_ladder = int(base["analysis.experiment.ladder_swings"])
    if n_ladder > 0:
        # issue 22: where trips are lost (each layer replaced by the truth in turn)
        from services.analysis import ladder as lad

        w0 = time.perf_counter()
        say(f"    trip ladder over up to {n_ladder} elicited swings")
        lt = lad.ladder(sessions[:n_trials], base, str(model), max_swings=n_ladder)
        (out / "ladder.json").write_text(json.dumps(lt, indent=1, default=str) + "\n")
        lt.pop("rows", None)
        doc["ladder"] = lt
        doc["avoidable_trip_rate"] = lt.get("avoidable_trip_rate")
        doc["reactive_avoided_of_avoidable"] = lt.get("reactive_avoided_of_avoidable")
        drawn.append(lad.figure(lt, out / "figures"))
        sub["ladder_s"] = time.perf_counter() - w0
    doc["figures"] = {d.name: ("ok" if d.png else "skipped") + (f": {d.note}" if d.note else "") for d in drawn}
    doc["paper"] = paper_block(doc)
    elicitation["trials_baseline_trip_rate"] = (doc.get("minjerk") or {}).get("trip_rate")
    doc["elicitation"] = elicitation
    timing["analysis"] = clock() - t
    timing["total"] = clock() - t_all
    extra_figs = [normal] if normal is not None else []
    doc["experiment"] = {
        "seed": seed, "user_gait": str(user_gait) if user_gait else "default",
        "training_min": base["analysis.experiment.training_min"], "trials": n_trials,
        "trial_min": base["analysis.experiment.trial_min"],
        "recordings": [str(p.name) for p in [*recs, *trials, *extra_figs]], "gp_model": model.name,
        "runs": runs, "workers": workers,
        # wall and CPU seconds per stage (CPU: this process and its finished worker processes)
        "timing_s": {f"{k}_s": round(v[0], 2) for k, v in timing.items()},
        "cpu_s": {f"{k}_s": round(v[1], 2) for k, v in timing.items()},
        "analysis_timing_s": {k: round(v, 2) for k, v in sub.items()},
        "trial_timing_s": trial_timing,
    }
    doc = clean(doc)
    (out / "summary.json").write_text(json.dumps(doc, indent=2, default=str) + "\n")
    (out / "report.html").write_text(rep.render(doc, drawn, title=f"SwingSafe experiment (seed {seed})",
                                                sources=[str(p) for p in trials]))
    say(f"done in {timing['total'][0]:.0f} s ({timing['total'][1]:.0f} s of CPU): {out / 'summary.json'}, "
        f"{out / 'report.html'}")
    return doc
