"""The dashboard against the real lab: ``swingsafe up`` (embedded router, every service, the dashboard)."""
from __future__ import annotations

import sys
import time

import pytest

from tests.conftest import ROOT, Proc, free_port, wait_port
from tests.web import lab as L
from tests.web.test_browser import SMALL, _input, open_tuning, set_field, unlock, wait_js, wait_text, wait_value

pytestmark = [pytest.mark.browser, pytest.mark.integration]

PASS = "real-lab-pass-7"


def test_dashboard_on_swingsafe_up(tmp_path, artifacts):
    port, rport = free_port(), free_port()
    up = Proc([sys.executable, "-m", "services.cli", "up", "--port", str(port), "--max-s", "170",
               "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={tmp_path / 'state'}",
               "--set", f"recorder.dir={tmp_path / 'rec'}", "--set", f"dashboard.passcode={PASS}"], cwd=ROOT)
    out = L.Reader(up)
    try:
        url = out.wait_for("dashboard: http", 60).split("dashboard:", 1)[1].strip()
        wait_port(port, 90)    # up prints the address before the dashboard process listens
        with L.browser() as br:
            page = L.open_page(br, url + SMALL, 1000, 760)
            # live: the estimate advances and the services are healthy
            t1 = float(wait_js(page, "() => { const e = document.getElementById('ss-est');"
                                     " const t = e && parseFloat(e.dataset.t); return Number.isFinite(t) && t; }", 60))
            for svc in ("acquisition", "estimation", "prediction", "planning", "recorder"):
                wait_js(page, "(s) => { const r = document.querySelector(`tr[data-service='${s}']`);"
                              " return r && r.dataset.level !== 'dead' && r.dataset.level !== 'unseen'; }", 60, svc)
            t2 = float(page.locator("#ss-est").get_attribute("data-t"))
            assert t2 > t1, "the live estimate advances"
            # tuning through the planner: refused for a viewer, applied and acknowledged for the clinician
            open_tuning(page, "planning")
            wait_js(page, "() => [...document.querySelectorAll('label')].some(x => x.textContent.trim() === 'buffer_deg (deg)')", 20)
            before = _input(page, "buffer_deg (deg)").input_value()
            new = "3.5" if before != "3.5" else "4.5"
            set_field(page, "buffer_deg (deg)", "6.5" if before != "6.5" else "7.5")
            wait_text(page, "refused — the clinician passcode is needed", 60)
            wait_value(page, "buffer_deg (deg)", before, 60)
            unlock(page, PASS)
            wait_text(page, "role: clinician", 60)
            for attempt in range(3):       # a starved page may drop a keystroke: the clinician types again
                set_field(page, "buffer_deg (deg)", new)
                try:
                    wait_text(page, f"applied by planning, in force {new}", 25)
                    break
                except Exception:
                    txt = page.evaluate("() => document.body.innerText")
                    i = txt.find("Live tuning")
                    print(f"attempt {attempt}: tuning panel says: " + txt[i:i + 200].replace("\n", " | "))
            else:
                raise AssertionError("the planner's acknowledgement was never shown")
            wait_value(page, "buffer_deg (deg)", new, 60)
            page.screenshot(path=str(artifacts / "dashboard_real_lab.png"), timeout=60000)
    finally:
        rc = up.stop()
        print(out.text()[-3000:])
    assert rc in (0, -15), rc
