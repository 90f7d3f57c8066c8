"""The dashboard against the real lab: ``swingsafe up`` (embedded router, every service, the dashboard)."""
from __future__ import annotations

import sys
import time

import pytest

from tests.conftest import ROOT, Proc, free_port, wait_port
from tests.web import lab as L
from tests.web.test_browser import (SMALL, _input, dismiss_webgl_notice, open_tuning, set_field, unlock, wait_js,
                                    wait_text, wait_value)

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.timeout(1500)]

PASS = "real-lab-pass-7"


def wait_mid_swing(page, timeout_s: float, controller: str = "") -> bool:
    """Best effort, for a screenshot: until the page shows an estimate 0.15-0.3 s into a swing (the
    header's data-swing-s), of ``controller`` if given.  A page drawing software WebGL on a loaded
    machine may miss every window."""
    try:
        wait_js(page, "(c) => { const e = document.getElementById('ss-est'); const s = e && parseFloat(e.dataset.swingS);"
                      " return s >= 0.15 && s <= 0.3 && document.body.innerText.includes('controller ' + c); }",
                timeout_s, controller)
        return True
    except AssertionError:
        return False


def test_dashboard_on_swingsafe_up(tmp_path, artifacts):
    port, rport = free_port(), free_port()
    up = Proc([sys.executable, "-m", "services.cli", "up", "--port", str(port), "--max-s", "900",
               "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={tmp_path / 'state'}",
               "--set", f"recorder.dir={tmp_path / 'rec'}", "--set", f"dashboard.passcode={PASS}",
               "--set", "rig.controller=ab"], cwd=ROOT)      # the paper's A/B: both controllers' panels
    out = L.Reader(up)
    try:
        url = out.wait_for("dashboard: http", 180).split("dashboard:", 1)[1].strip()
        wait_port(port, 240)    # up prints the address before the dashboard process listens
        with L.browser() as br:
            page = L.open_page(br, url + SMALL, 1000, 760, scene=False)     # drawn for the screenshots only
            # live: the estimate advances and the services are healthy
            t1 = float(wait_js(page, "() => { const e = document.getElementById('ss-est');"
                                     " const t = e && parseFloat(e.dataset.t); return Number.isFinite(t) && t; }", 240))
            for svc in ("acquisition", "estimation", "prediction", "planning", "recorder"):
                wait_js(page, "(s) => { const r = document.querySelector(`tr[data-service='${s}']`);"
                              " return r && r.dataset.level !== 'dead' && r.dataset.level !== 'unseen'; }", 240, svc)
            wait_js(page, "(t1) => parseFloat(document.getElementById('ss-est').dataset.t) > t1", 240, t1)
            # tuning through the planner: refused for a viewer, applied and acknowledged for the clinician
            open_tuning(page, "planning")
            wait_js(page, "() => [...document.querySelectorAll('label')].some(x => x.textContent.trim() === 'buffer_deg (deg)')", 180)
            before = _input(page, "buffer_deg (deg)").input_value()
            new = "3.5" if before != "3.5" else "4.5"
            set_field(page, "buffer_deg (deg)", "6.5" if before != "6.5" else "7.5")
            wait_text(page, "refused — the clinician passcode is needed", 180)
            wait_value(page, "buffer_deg (deg)", before, 180)
            unlock(page, PASS)
            wait_text(page, "role: clinician", 180)
            # typed once, after Enter on the refused value and the server putting back the value in
            # force: the change must go out (it used to be dropped by viser's number field, see web.tuning)
            set_field(page, "buffer_deg (deg)", new)
            wait_text(page, f"applied by planning, in force {new}", 180)
            wait_value(page, "buffer_deg (deg)", new, 180)
            L.show_scene(page)
            dismiss_webgl_notice(page)
            page.screenshot(path=str(artifacts / "dashboard_real_lab_tuning.png"), timeout=180000)
            # the real lab in the middle of a swing: status and scene, then the Fig. 4 / Fig. 3 panels
            page.set_viewport_size({"width": 1280, "height": 1000})
            page.get_by_text("Live tuning", exact=True).click()          # fold it away again
            page.evaluate("() => document.getElementById('ss-est').scrollIntoView()")   # re-rendered at 40 Hz
            wait_mid_swing(page, 60)
            page.screenshot(path=str(artifacts / "dashboard_real_lab.png"), timeout=180000)
            # the Fig. 4 / Fig. 3 panels of a reactive swing (rig.controller=ab), at once when the page
            # shows one: the 3-D view is hidden meanwhile (so the page keeps up), hence blank here
            page.evaluate("() => [...document.querySelectorAll('.u-title')].find(e => e.textContent.startsWith('ankle'))"
                          ".scrollIntoView({block: 'start'})")
            L.show_scene(page, False)
            wait_mid_swing(page, 120, "reactive")
            page.screenshot(path=str(artifacts / "dashboard_real_lab_panels.png"), timeout=180000)
    finally:
        rc = up.stop()
        print(out.text()[-3000:])
    assert rc in (0, -15), rc
