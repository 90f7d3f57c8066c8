"""A self-contained HTML report: the metrics table and the figures embedded as base64 PNG."""
from __future__ import annotations

import base64
import html
import json
from typing import Any

from services.analysis.plots import Drawn

ROWS = [
    ("swings", "swings"), ("trips", "trips"), ("trip_rate", "trip rate"), ("scuffs", "scuffs"),
    ("toe_strikes", "toe strikes"), ("landing_knee_deg.median", "landing knee, median (deg)"),
    ("landing_knee_deg.p90", "landing knee, p90 (deg)"), ("swing_grf_integral_ns.median", "swing ∫|GRF|, median (N·s)"),
    ("swing_grf_integral_ns.p90", "swing ∫|GRF|, p90 (N·s)"), ("toe_vs_hip_height_slope", "toe vs hip height slope"),
    ("counterfactual_trip_rate", "counterfactual trip rate (own plan followed perfectly)"),
    ("counterfactual_minjerk_trip_rate", "counterfactual: min-jerk on the same swings"),
]


def _get(d: Any, path: str) -> Any:
    for p in path.split("."):
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def render(doc: dict[str, Any], figures: list[Drawn], title: str = "SwingSafe session report",
           sources: list[str] | None = None) -> str:
    rows = "".join(f"<tr><td>{html.escape(lab)}</td><td>{_fmt(_get(doc, 'minjerk.' + k))}</td>"
                   f"<td>{_fmt(_get(doc, 'reactive.' + k))}</td></tr>" for k, lab in ROWS)
    overall = [("trip reduction (1 − reactive / min-jerk rate)", doc.get("trip_reduction")),
               ("counterfactual reduction", doc.get("counterfactual_reduction")),
               ("heel/toe RMSE in swing, with LIDAR (mm)", _get(doc, "estimation.heel_toe_rmse_mm")),
               ("heel/toe RMSE in swing, without LIDAR (mm)", _get(doc, "estimation.heel_toe_rmse_mm_no_lidar")),
               ("estimation note", _get(doc, "estimation.note") or None),
               ("planner cycle p50 (ms)", _get(doc, "planner.cycle_ms_p50")),
               ("planner cycle p99 (ms)", _get(doc, "planner.cycle_ms_p99")),
               ("QP failures", _get(doc, "planner.qp_failures")), ("fallbacks", _get(doc, "planner.fallbacks")),
               ("trip source", doc.get("trip_source")),
               ("elicitation depth, mean (m; calibrated to the user: issue 22)", _get(doc, "elicitation.depth_mean_m")),
               ("baseline trip rate at that depth (calibration walk)", _get(doc, "elicitation.baseline_trip_rate")),
               ("avoidable trip rate (trip ladder)", doc.get("avoidable_trip_rate")),
               ("reactive: avoided of the avoidable trips", doc.get("reactive_avoided_of_avoidable")),
               ("trip ladder: largest loss", _get(doc, "ladder.largest_loss.between"))]
    overall_html = "".join(f"<tr><td>{html.escape(k)}</td><td colspan=2>{_fmt(v)}</td></tr>" for k, v in overall)
    paper = doc.get("paper")
    paper_html = ""
    if isinstance(paper, dict):
        cmp_rows = paper.get("comparison", [])
        paper_html = "<h2>Against the paper</h2><table><tr><th>quantity</th><th>paper</th><th>SwingSafe</th></tr>" + "".join(
            f"<tr><td>{html.escape(r['quantity'])}</td><td>{_fmt(r['paper'])}</td><td>{_fmt(r['swingsafe'])}</td></tr>"
            for r in cmp_rows) + "</table>"
    figs = []
    for f in figures:
        if f.png is not None:
            b64 = base64.b64encode(f.png).decode()
            figs.append(f'<figure><img alt="{f.name}" src="data:image/png;base64,{b64}"/>'
                        f"<figcaption>{html.escape(f.name)}{' — ' + html.escape(f.note) if f.note else ''}</figcaption></figure>")
        else:
            figs.append(f"<p class=skip>{html.escape(f.name)} skipped: {html.escape(f.note)}</p>")
    src = "".join(f"<li>{html.escape(s)}</li>" for s in (sources or []))
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}}
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:4px 8px;text-align:left}}
th{{background:#f0f0f0}}figure{{margin:1.5em 0}}img{{max-width:100%}}.skip{{color:#a60}}
pre{{background:#f7f7f7;padding:1em;overflow:auto;font-size:12px}}</style></head><body>
<h1>{html.escape(title)}</h1>
<ul>{src}</ul>
<h2>Outcome metrics</h2>
<table><tr><th>metric</th><th>minimum jerk</th><th>proposed (reactive)</th></tr>{rows}{overall_html}</table>
{paper_html}
<h2>Figures</h2>
{''.join(figs)}
<h2>All metrics (JSON)</h2>
<pre>{html.escape(json.dumps(doc, indent=2, default=str))}</pre>
</body></html>
"""
