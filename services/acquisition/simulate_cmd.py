"""``swingsafe simulate``: a batch closed-loop session to one MCAP (ARCHITECTURE.md, CLI contract).

The rig, the planner and — for reactive swings — the estimator and the hip
predictor run in one process in lockstep (:func:`services.common.lockstep.run_batch`):
rig time is the only clock, so a run is deterministic for its seed and as fast
as the code allows.  Every message on the bus goes to the recording (JSON with
a JSON Schema per channel, so Foxglove opens it), logged at its rig time.
"""
from __future__ import annotations

import importlib
import json
import math
import sys
import time
from pathlib import Path

from services.common.errors import UserError

HELP = "batch closed-loop session to MCAP (rig + controllers in lockstep, deterministic per seed)"

# Node classes per controller, beyond the rig: (module, class).
PIPELINE = {
    "minjerk": [("services.planning.node", "PlanningNode")],
    "reactive": [("services.estimation.node", "EstimationNode"), ("services.prediction.node", "PredictionNode"),
                 ("services.planning.node", "PlanningNode")],
}


def add_arguments(p) -> None:
    p.add_argument("--minutes", type=float, required=True, help="simulated minutes")
    p.add_argument("--controller", choices=("minjerk", "reactive", "ab"), default="minjerk")
    p.add_argument("--trip-elicitation", action="store_true", help="lower the hip on every swing")
    p.add_argument("--user-gait", metavar="CSV", help="drive the user from a user-gait CSV")
    p.add_argument("--gp", metavar="MODEL", help="hip predictor model (from train-gp), for reactive swings")
    p.add_argument("--seed", type=int, default=None, help="seed (default: rig.seed)")
    p.add_argument("--out", required=True, metavar="REC.mcap", help="recording to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _node_classes(controller: str) -> list[type]:
    from services.acquisition.node import AcquisitionNode

    wanted = list(PIPELINE["minjerk"]) if controller == "minjerk" else list(PIPELINE["reactive"])
    classes, missing = [AcquisitionNode], []
    for mod, cls in wanted:
        try:
            classes.append(getattr(importlib.import_module(mod), cls))
        except (ModuleNotFoundError, AttributeError):
            missing.append(f"{mod}.{cls}")
    return classes, missing


def simulate(cfg, minutes: float, out: str | Path, progress: bool = True, on_step=None, on_second=None) -> dict:
    """Run one session; returns a summary (also written into the recording's metadata).

    ``on_step(nodes)`` is called after each step, once its messages are written (the bench times steps);
    ``on_second()`` once per simulated second (progress from worker processes)."""
    from schemas import resolution
    from services.common import mcap_io
    from services.common.lockstep import run_batch

    if not (minutes > 0 and math.isfinite(minutes)):
        raise UserError(f"--minutes {minutes}: must be a positive number")
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise UserError(f"--out {out}: directory {out.parent} does not exist")
    classes, missing = _node_classes(cfg["rig.controller"])
    if "services.estimation.node.EstimationNode" in missing:
        # No estimator yet: the planner may take the pose from truth (sim only), as documented there.
        cfg = cfg.copy()
        cfg.set("planner.pose_source", "truth")
    t_end = minutes * 60.0
    writer = mcap_io.McapWriter(out, metadata={"swingsafe.simulate": {
        "minutes": repr(minutes), "controller": cfg["rig.controller"], "seed": str(cfg["rig.seed"]),
        "trip_elicitation": str(bool(cfg["trip.enabled"])).lower(), "user_gait": cfg["gait.user_gait_csv"] or "default",
        "nodes": ",".join(c.__name__ for c in classes), "missing_nodes": ",".join(missing)},
        "resolution": resolution.metadata()})
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=round(t_end), unit="sim s", file=sys.stderr, leave=False, dynamic_ncols=True)

    write = writer.write_rig_time

    def on_messages(nodes, items):
        # once per step: the step's messages, logged at their rig time (no t: this step's)
        write(items, round(nodes[0].sim.t * 1e9))

    def until(nodes):
        sim = nodes[0].sim
        if sim.step_index % 1000 == 0 and sim.step_index:
            if bar is not None:
                bar.update(1)
            if on_second is not None:
                on_second()
        return sim.t >= t_end - 1e-9

    wall0, cpu0 = time.perf_counter(), time.process_time()
    try:
        nodes = run_batch(classes, cfg, until=until, on_messages=on_messages, on_step=on_step)
    except BaseException:
        writer.close()     # what was simulated stays a complete recording
        raise
    finally:
        if bar is not None:
            bar.close()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    node = nodes[0]
    counts = dict(node.sim.counts)
    summary = {
        "sim_s": round(node.sim.t, 3), "wall_s": round(wall, 3), "realtime_factor": round(node.sim.t / wall, 2),
        "cpu_s": round(cpu, 3), "realtime_factor_cpu": round(node.sim.t / max(cpu, 1e-9), 2),
        "swings": counts["swings"], "tripped_swings": counts["tripped_swings"],
        "trip_rate": counts["tripped_swings"] / counts["swings"] if counts["swings"] else 0.0,
        "scuffs": counts["scuffs"], "toe_strikes": counts["toe_strikes"],
        "published": {k: v for k, v in node.published.items()} | {
            "sensors/batch": node.sensor_batch.sent, "truth/batch": node.truth_batch.sent},
        "fallbacks": node.n_fallbacks, "plans": node.n_plans, "hip_fit_offset_m": node.sim.hip_fit_offset_m,
        "missing_nodes": missing,
    }
    writer.add_metadata("swingsafe.simulate.summary", {k: json.dumps(v) for k, v in summary.items()})
    writer.close()
    return summary


def run(args, cfg) -> int:
    sets = {"rig.controller": args.controller}
    if args.seed is not None:
        sets["rig.seed"] = args.seed
    if args.trip_elicitation:
        sets["trip.enabled"] = True
    if args.user_gait:
        from services.acquisition.user_gait_csv import load_user_gait_csv
        load_user_gait_csv(args.user_gait)      # refuse a bad file before anything starts
        sets["gait.user_gait_csv"] = str(args.user_gait)
    if args.gp:
        if not Path(args.gp).exists():
            raise UserError(f"--gp {args.gp}: no such model file")
        sets["gp.model_path"] = str(args.gp)
    cfg.update(sets)
    if args.user_gait:   # fit the rig to the user where the configuration leaves it (issue 14); warn if unwalkable
        from services.acquisition.gait_fit import apply_fit
        apply_fit(cfg, args.user_gait, say=lambda m: print(f"swingsafe simulate: {m}", file=sys.stderr))
    if args.controller != "minjerk" and not args.gp:
        print("swingsafe simulate: no --gp model: reactive swings run on the minimum-jerk fallback",
              file=sys.stderr)
    s = simulate(cfg, args.minutes, args.out, progress=not args.no_progress)
    print(f"wrote {args.out}: {s['sim_s']:.0f} s simulated in {s['wall_s']:.1f} s ({s['realtime_factor']}x), "
          f"{s['swings']} swings, {s['tripped_swings']} with a trip ({100 * s['trip_rate']:.0f}%: "
          f"{s['scuffs']} scuffs, {s['toe_strikes']} toe strikes)"
          + (f"; missing nodes: {', '.join(s['missing_nodes'])}" if s["missing_nodes"] else ""), file=sys.stderr)
    return 0
