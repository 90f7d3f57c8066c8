"""What the dashboard shows as text: the header, the status and health table, the recorder line.

Functions of the node's state (:class:`web.dashboard.DashboardNode`), no widgets of their own.
For tests: the header carries ``<span id="ss-est" data-t data-recv data-sent data-swing-s>``, the
health table ``tr[data-service][data-level][data-since]`` and ``table[data-at]``.
"""
from __future__ import annotations

import html
import math
import time

from web.recording import RecorderState
from web.state import LabView

EXPECTED = ("acquisition", "estimation", "prediction", "planning", "recorder")
LEVEL_COLOR = {"ok": "#1e7e34", "warn": "#b36b00", "dead": "#d00000", "unseen": "#888888"}


# viser draws the 3-D view in a div (position relative, z-index 0) that an IntersectionObserver watches:
# hidden, it is not drawn at all, while every message is still applied (GUI, panels, status stay live)
HIDE_SCENE_CSS = ('<style>div[style*="z-index: 0"]:has(> div > div > canvas) { display: none !important; }'
                  '</style>')


def masked_field_css(handle) -> str:
    """A ``<style>`` that shows one viser text field's characters as discs, like a password field.

    viser 1.1.1 has no password input (``add_text`` takes label, initial value, multiline,
    disabled, visible, hint; its client renders a plain Mantine ``TextInput`` with no ``type``).
    The CSS property ``-webkit-text-security`` obscures a text field in Chromium, Safari and
    Firefox (since 114).  The typed value still goes to the server (it must: the passcode is
    checked there) and is cleared from the field after each attempt; it is never echoed.  The
    field is found by its label, whose ``for`` is the element's uuid (the input has no id): the
    row that holds that label, and only that row.
    """
    uuid = handle._impl.uuid
    sel = f'.mantine-Flex-root:has(> * > * > label[for="{uuid}"]) input'
    return f"<style>{sel} {{ -webkit-text-security: disc; text-security: disc; }}</style>"


def recorder_text(rs: RecorderState) -> str:
    """What the Recording folder says under its buttons: the recorder's own state."""
    esc = html.escape
    if rs.error:
        txt = f"recorder error: {esc(rs.error)}"
    elif rs.recording:
        txt = f"● recording **{esc(rs.session)}**: {rs.messages} messages, {rs.bytes / 1e6:.1f} MB"
    else:
        txt = f"not recording; last saved {esc(rs.path)}" if rs.path else "not recording"
    if not rs.last_ok and rs.last_reason:
        txt += f" · last command refused: {esc(rs.last_reason)}"
    if rs.warning:
        txt += f" · ⚠ {esc(rs.warning)}"
    return txt


def header_html(node, v: LabView | None = None) -> str:
    v = v or getattr(node, "view", None)
    e = v.estimate if v is not None else None
    mode = "replay" if getattr(node, "replay_view", None) is not None else "live"
    t = e.t if e is not None else math.nan
    recv = v.estimate_wall if v is not None else math.nan
    sw = v.current if v is not None else None
    swing_s = t - sw.t0 if sw is not None and sw.t_end is None and v.phase == "swing" else math.nan
    return (f"<div style='font-size:0.9em'><b>SwingSafe</b> · rig <b>{html.escape(node.rig)}</b> · {mode} · "
            f"estimate t = <span id='ss-est' data-t='{t:.6f}' data-recv='{recv:.6f}' "
            f"data-sent='{time.time():.6f}' data-swing-s='{swing_s:.3f}'>{t:.3f}</span> s</div>")


def status_html(node, v: LabView) -> str:
    wall = time.time()
    e = v.estimate
    cur = v.current
    ctrl = cur.controller if cur is not None else (v.truth.controller if v.truth else "-")
    rows = [f"<div style='font-size:0.85em;line-height:1.35'>"
            f"<b>gait</b> phase <b id='ss-phase'>{v.phase}</b> · swing <b id='ss-swing'>{v.swing_count}</b>"
            f" · controller <b>{html.escape(str(ctrl))}</b>"]
    trips = v.trip_table()
    if trips:
        rows.append("<br><b>trips</b> " + " · ".join(
            f"{html.escape(c)}: {k}/{n} ({(r * 100 if r == r else 0):.0f}%)" for c, n, k, r in trips))
    ps = v.planner_stats()
    rows.append(f"<br><b>planner</b> cycle p50 {ps['solve_ms_p50']:.2f} ms, max {ps['solve_ms_max']:.2f} ms · "
                f"QP <b>{html.escape(ps['status'])}</b> · QP failures {ps['qp_failures']} · "
                f"fallbacks {ps['fallbacks']}" + (f" · mode {html.escape(ps['mode'])}" if ps["mode"] else ""))
    est = v.services.get("estimation")
    ekf = ""
    if est is not None and est.status is not None:
        rej = {k.removeprefix("ekf.").removesuffix("_rejected").removesuffix("_rejections"): val
               for k, val in est.status.counters.items() if "reject" in k}
        ekf = " · rejections " + (", ".join(f"{html.escape(k)} {val:.0f}" for k, val in sorted(rej.items())) or "0")
    rows.append(f"<br><b>EKF</b> <span id='ss-ekf-rate'>{node.est_rate:.0f}</span> Hz (estimates received)" + ekf +
                (" · LIDAR used" if e is not None and e.lidar_used else ""))
    rs = node.rec_state
    if rs is not None:
        age = wall - node.rec_state_wall
        if rs.error:
            rec = f"<span style='color:#d00000'><b>recorder error: {html.escape(rs.error)}</b></span>"
        elif rs.recording:
            rec = (f"<span style='color:#d00000'>● recording</span> <b>{html.escape(rs.session)}</b> "
                   f"{rs.messages} msgs, {rs.bytes / 1e6:.1f} MB → {html.escape(rs.path)}")
        else:
            rec = "not recording" + (f" (last: {html.escape(rs.path)})" if rs.path else "")
        if not rs.last_ok and rs.last_reason:
            rec += f" · last command refused: {html.escape(rs.last_reason)}"
        if age > 3.0:
            rec += " · <span style='color:#d00000'>recorder silent</span>"
        rows.append(f"<br><b>recording</b> <span id='ss-rec'>{rec}</span>")
    rows.append(f"<table id='ss-health' data-at='{wall:.3f}' style='border-collapse:collapse;margin-top:4px;"
                "width:100%;font-size:0.92em;line-height:1.3'>"
                "<style>#ss-health td, #ss-health th {padding: 0 0.2em}</style>"
                "<tr style='white-space:nowrap'><th align=left>service</th><th>alive</th><th>heartbeat</th>"
                "<th align=right>rate</th><th align=right>late p99</th><th align=left>&nbsp;state</th></tr>")
    health = v.health(wall, node.stale_after)
    names = list(EXPECTED) + [n for n in health if n not in EXPECTED]
    for name in names:
        h = health.get(name)
        if h is None:
            level, cells = "unseen", ("–", "–", "–", "–", "not seen")
        else:
            level = h["level"]
            svc = v.services[name]
            late = h["lateness_ms"]
            cells = ("yes" if svc.alive else "no",
                     f"{h['age_s']:.1f} s" if math.isfinite(h["age_s"]) else "–",
                     f"{h['rate_hz']:.0f} Hz" if h["rate_hz"] == h["rate_hz"] else "–",
                     (f"{late:.1f} ms" if late < 100 else f"{late / 1e3:.1f} s") if late == late else "–",
                     html.escape(h["why"] or h["state"]))
        col = LEVEL_COLOR[level]
        prev = node._levels.get(name)
        if prev is None or prev[0] != level:
            node._levels[name] = prev = (level, wall)
        rows.append(f"<tr data-service='{html.escape(name)}' data-level='{level}' data-since='{prev[1]:.3f}' "
                    f"style='color:{col};vertical-align:top'>"
                    f"<td style='white-space:nowrap'><b>{'●' if level != 'unseen' else '○'} {html.escape(name)}</b></td>"
                    + "".join(f"<td align={a} style='white-space:nowrap'>{x}</td>"
                              for a, x in zip(("center", "center", "right", "right"), cells[:-1]))
                    + f"<td>&nbsp;{cells[-1]}</td></tr>")
    rows.append("</table></div>")
    return "".join(rows)
