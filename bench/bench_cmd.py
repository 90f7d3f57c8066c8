"""``swingsafe bench [--json]``: per-stage timings, from every ``bench/bench_*.py`` module.

Each module has ``run(quick: bool) -> dict`` of named statistics (medians and
p99s, in the units their names carry).  Stages run one after another in one
process so that their figures are comparable side by side.
"""
from __future__ import annotations

import importlib
import json
import pkgutil
import platform
import sys
import time

import bench
from services.common.errors import UserError

HELP = "per-stage timings (EKF step, GP forecast, planner cycle, rig, pipeline latency): medians and p99"


def stages() -> list[str]:
    return sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules(bench.__path__) if m.name.startswith("bench_")
                  and m.name != "bench_cmd")


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--quick", action="store_true", help="fewer iterations (for smoke tests)")
    p.add_argument("--only", action="append", default=[], help="run only these stages (repeatable)")


def run(args, cfg) -> int:
    from services.lab.child import signals_as_exit

    # SIGTERM/SIGHUP (`timeout`, a closed terminal) unwind like Ctrl-C: each stage's cleanup stops what it started
    with signals_as_exit():
        return _run(args)


def _run(args) -> int:
    names = stages()
    for n in args.only:
        if n not in names:
            raise UserError(f"unknown bench stage {n!r}; one of {', '.join(names)}")
    selected = args.only or names
    results: dict = {"machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                                 "cpus": __import__("os").cpu_count()}, "stages": {}}
    for name in selected:
        mod = importlib.import_module(f"bench.bench_{name}")
        t0 = time.perf_counter()
        try:
            res = mod.run(quick=args.quick)
        except Exception as e:  # noqa: BLE001 - one broken stage must not hide the others (a signal is no Exception)
            res = {"error": f"{type(e).__name__}: {e}"}
        res["wall_s"] = round(time.perf_counter() - t0, 3)
        results["stages"][name] = res
        if not args.json:
            print(f"[{name}]")
            for k, v in res.items():
                print(f"  {k:40s} {v}")
            sys.stdout.flush()
    if args.json:
        print(json.dumps(results, indent=2, default=float))
    return 0
