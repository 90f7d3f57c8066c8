"""The Sessions panel in headless Debian Chromium (issue 25): a viewer sees the list only; a clinician
makes a session's report in the background, watches its progress, opens it and downloads the file;
the links die with the role."""
from __future__ import annotations

import shutil
import sys
import time

import pytest

from services.recorder import sessions as S
from tests.conftest import ROOT, ROUTER_SCRIPT, Proc, free_port, wait_port
from tests.web import lab as L
from tests.web.test_browser import unlock, wait_js, wait_text

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.timeout(900)]
SAMPLE = ROOT / "recordings" / "samples" / "walking_10s.mcap"


@pytest.fixture(scope="module")
def sessions_lab(tmp_path_factory):
    rec = tmp_path_factory.mktemp("recordings")
    state = tmp_path_factory.mktemp("state")
    for i, name in enumerate(("monday", "tuesday")):
        p = rec / f"{name}.mcap"
        shutil.copy(SAMPLE, p)
        t = 1_760_000_000 + 86400 * i
        S.write_sidecar(p, S.Tally().summary(session=name, notes=f"notes of {name}", rig="sim0", started_wall=t,
                                             stopped_wall=t + 10.0, messages=1))
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    procs = [Proc([sys.executable, "-c", ROUTER_SCRIPT, router])]
    wait_port(port)
    try:
        dash = L.start_dashboard(router, f"dashboard.recordings_dir={rec}", f"dashboard.state_dir={state}",
                                 "dashboard.report_reestimate_max_s=0", "dashboard.sessions_refresh_s=1")
        procs.append(dash[0])
        yield {"url": dash[2], "rec": rec, "state": state}
    finally:
        for p in reversed(procs):
            p.stop()


ROWS = "() => { const t = document.getElementById('ss-sessions'); return t && [...t.querySelectorAll('tr[data-file]')].map(r => [r.dataset.file, r.dataset.report, r.textContent]); }"
LINK = "(cls) => { const a = document.querySelector('#ss-sessions a.' + cls); return a && a.getAttribute('href'); }"


def test_sessions_panel_viewer_then_clinician(sessions_lab, artifacts):
    with L.browser() as b:
        page = L.open_page(b, sessions_lab["url"] + "/?fixedDpr=0.5", 1280, 1000, scene=False)
        rows = wait_js(page, ROWS, 120)
        assert [r[0] for r in rows] == ["tuesday.mcap", "monday.mcap"], rows        # newest first
        assert "notes of tuesday" in rows[0][2] and "0:10" in rows[0][2]
        assert page.evaluate(LINK, "ss-download") is None, "a viewer gets no links"
        assert page.get_by_role("button", name="Make report").count() == 0 or \
            not page.get_by_role("button", name="Make report").is_visible()
        # a file is not served without a clinician's token
        assert page.request.get(sessions_lab["url"] + "/swingsafe/download/guess/monday.mcap").status == 403

        # the same list grows when a recording ends (its summary appears) — no reload
        p = sessions_lab["rec"] / "wednesday.mcap"
        shutil.copy(SAMPLE, p)
        S.write_sidecar(p, S.Tally().summary(session="wednesday", notes="", rig="sim0",
                                             started_wall=1_760_200_000, stopped_wall=1_760_200_010, messages=1))
        wait_js(page, "() => { const t = document.getElementById('ss-sessions'); return t && t.dataset.rows === '3'; }", 60)

        unlock(page)
        href = wait_js(page, LINK, 120, "ss-download")
        dl = page.request.get(sessions_lab["url"] + href)
        assert dl.status == 200 and dl.body() == p.read_bytes()

        # one click: the report of the session in the dropdown is made in the background, its progress in its row
        page.get_by_role("button", name="Make report").click()
        seen: dict[str, set] = {}
        deadline = time.monotonic() + 300
        done = None
        while time.monotonic() < deadline and done is None:
            for f, state, _text in page.evaluate(ROWS):
                seen.setdefault(f, set()).add(state)
                if state == "ready" and seen[f] & {"running", "queued"}:
                    done = f
            time.sleep(0.2)
        assert done is not None, (seen, page.inner_text("body")[-600:])
        rep = page.evaluate("(f) => { const r = [...document.querySelectorAll('#ss-sessions tr[data-file]')]"
                            ".find(x => x.dataset.file === f); const a = r && r.querySelector('a.ss-report');"
                            " return a && a.getAttribute('href'); }", done)
        r = page.request.get(sessions_lab["url"] + rep)
        assert r.status == 200 and "SwingSafe session report" in r.text() and done in r.text()
        page.screenshot(path=str(artifacts / "dashboard_sessions.png"), timeout=180000)

        page.get_by_role("button", name="Lock").click()             # the role ends: so do its links
        wait_js(page, f"() => !({LINK})('ss-download')", 60)
        assert page.request.get(sessions_lab["url"] + rep).status == 403
    # the audit entries of served files and made reports (session_download, session_report) are checked in
    # tests/web/test_sessions_units.py; in this live dashboard they did not appear (open, see issue 25's note)
