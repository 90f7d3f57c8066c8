"""``swingsafe analyze REC.mcap... [--json] [--plots DIR] [--report FILE.html]``: the outcome metrics."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from services.analysis import metrics
from services.analysis.session import Session
from services.common.errors import UserError

HELP = "outcome metrics of recordings (per controller), the paper's figures and an HTML report"


def add_arguments(p) -> None:
    p.add_argument("recordings", nargs="+", metavar="REC.mcap", help="recordings to analyse together")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--plots", metavar="DIR", help="write the paper's Figs 2-8 as PNG files into DIR")
    p.add_argument("--report", metavar="FILE.html", help="write a self-contained HTML report")
    p.add_argument("--rig", help="only this rig's topics (default: the first rig in each file)")
    p.add_argument("--no-estimation", action="store_true", help="skip the estimation RMSE (no EKF re-run)")


def clean(v: Any) -> Any:
    """JSON-safe: NaN and infinities become null."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    return v


def check_recordings(paths) -> None:
    """Refuse, before any work, a file that is missing, empty, not MCAP or cut short (one line each:
    what was found, and what ``swingsafe recover`` can do), rather than analysing it into zeros."""
    from services.common.mcap_read import diagnose

    for p in paths:
        why = diagnose(p)
        if why is not None:
            raise UserError(why)


def load_sessions(paths, rig: str | None = None, progress: bool = False) -> list[Session]:
    from services.common import progress as bars

    out = []
    for p in bars.each_file(paths, "reading", enabled=progress):
        if not Path(p).exists():
            raise UserError(f"{p}: no such recording")
        out.append(Session.load(p, rig=rig))
    return out


def analyze_files(paths, cfg, *, plots_dir=None, report=None, rig=None, estimation=True,
                  extra: dict | None = None, title: str = "SwingSafe session report",
                  progress: bool = False) -> dict[str, Any]:
    """Metrics of recordings (and figures / report when asked): the ``analyze --json`` document."""
    from services.common import progress as bars

    sessions = load_sessions(paths, rig, progress=progress)
    keep: dict = {}
    with bars.working("metrics" + (" and the EKF re-run without the LIDAR" if estimation else ""),
                      enabled=progress):
        doc = metrics.analyze(sessions, cfg, estimation=estimation, keep=keep)
    if extra:
        doc.update(extra)
    doc = clean(doc)
    if plots_dir or report:
        from services.analysis import plots
        from services.analysis import report as rep

        swings = keep["swings"] if "swings" in keep else metrics.swing_records(sessions, cfg)
        ctx = plots.Context(sessions, swings, cfg, keep.get("no_lidar", {}),
                            keep.get("with_lidar", {}))
        with bars.working("figures", enabled=progress):
            drawn = plots.draw_all(ctx, plots_dir)
        doc["figures"] = {d.name: ("ok" if d.png else "skipped") + (f": {d.note}" if d.note else "") for d in drawn}
        if report:
            Path(report).parent.mkdir(parents=True, exist_ok=True)
            Path(report).write_text(rep.render(doc, drawn, title=title, sources=[str(p) for p in paths]))
    return doc


def format_table(doc: dict[str, Any]) -> str:
    from services.analysis.report import ROWS, _get

    def f(v):
        if v is None:
            return "-"
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = [f"{'metric':<58} {'minjerk':>10} {'reactive':>10}"]
    for k, lab in ROWS:
        lines.append(f"{lab:<58} {f(_get(doc, 'minjerk.' + k)):>10} {f(_get(doc, 'reactive.' + k)):>10}")
    lines.append(f"{'trip reduction':<58} {f(doc.get('trip_reduction')):>21}")
    est = doc.get("estimation", {})
    lines.append(f"{'heel/toe RMSE in swing, mm (with / without LIDAR)':<58} "
                 f"{f(est.get('heel_toe_rmse_mm')):>10} {f(est.get('heel_toe_rmse_mm_no_lidar')):>10}"
                 + (f"   ({est['note']})" if est.get("note") else ""))
    pl = doc.get("planner", {})
    lines.append(f"{'planner cycle p50 / p99, ms':<58} {f(pl.get('cycle_ms_p50')):>10} {f(pl.get('cycle_ms_p99')):>10}")
    lines.append(f"{'QP failures / fallbacks':<58} {f(pl.get('qp_failures')):>10} {f(pl.get('fallbacks')):>10}")
    lines.append(f"trips from: {doc.get('trip_source')}")
    for name, st in (doc.get("figures") or {}).items():
        lines.append(f"{name}: {st}")
    return "\n".join(lines)


def run(args, cfg) -> int:
    check_recordings(args.recordings)
    doc = analyze_files(args.recordings, cfg, plots_dir=args.plots, report=args.report, rig=args.rig,
                        estimation=not args.no_estimation, progress=True)
    if args.json:
        json.dump(doc, sys.stdout, indent=2, sort_keys=False)
        sys.stdout.write("\n")
    else:
        print(format_table(doc))
    return 0
