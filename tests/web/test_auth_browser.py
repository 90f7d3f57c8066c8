"""Named accounts in a real browser (headless Debian Chromium): the page asks for an account and a
password (obscured), says nothing of a demo passcode once accounts exist, refuses a wrong password,
logs a clinician in, shows the audit entries to the clinician only, and logs out.

A dashboard over a real zenoh router with an ``estimation`` service shell; accounts are made with
the real ``Accounts`` store in the dashboard's state folder.
"""
from __future__ import annotations

import sys

import pytest

from services.common import audit
from tests.conftest import ROOT, ROUTER_SCRIPT, Proc, free_port, wait_port
from tests.web import lab as L
from tests.web.test_browser import _input, set_field, wait_js, wait_text
from web.auth import Accounts

pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.timeout(1200)]
PW = "clinician-password-9"


@pytest.fixture(scope="module")
def accounts_lab(tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    Accounts(state).add("carla", PW, "clinician")
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    procs = [Proc([sys.executable, "-c", ROUTER_SCRIPT, router])]
    wait_port(port)
    try:
        procs.append(Proc([sys.executable, "-m", "tests.web.param_node", router, "estimation"],
                          env={"SWINGSAFE_LAB_SECRET": L.SECRET, "SWINGSAFE_STATE_DIR": str(state)}, cwd=ROOT))
        dash = L.start_dashboard(router, f"dashboard.state_dir={state}")
        procs.append(dash[0])
        yield {"url": dash[2], "state": state}
    finally:
        for p in reversed(procs):
            p.stop()


MASKED = "el => getComputedStyle(el).webkitTextSecurity || getComputedStyle(el).getPropertyValue('-webkit-text-security')"
LABELS = "() => [...document.querySelectorAll('label')].map(x => x.textContent.trim())"


def test_account_login_in_the_browser(accounts_lab, artifacts):
    with L.browser() as b:
        page = L.open_page(b, accounts_lab["url"] + "/?fixedDpr=0.5", 1280, 1000, scene=False)
        wait_js(page, f"() => ({LABELS})().includes('account')", 120)
        labels = page.evaluate(LABELS)
        assert "password" in labels and "passcode" not in labels, labels
        assert page.get_by_text("Demo mode", exact=False).count() == 0, "accounts exist: no demo passcode"
        set_field(page, "account", "carla", enter=False)
        set_field(page, "password", "not-the-password", enter=False)
        pw = _input(page, "password")
        assert pw.evaluate(MASKED) == "disc", "the password is obscured"
        assert _input(page, "account").evaluate(MASKED) != "disc", "only the password field"
        page.get_by_role("button", name="Log in").click()
        wait_text(page, "wrong account name or password")
        wait_js(page, "() => { const l = [...document.querySelectorAll('label')].find(x => x.textContent.trim() "
                      "=== 'password'); return l && l.closest('.mantine-Flex-root').querySelector('input').value === ''; }")
        assert page.get_by_text("audit", exact=True).count() == 0, "a viewer sees no audit entries"
        set_field(page, "account", "carla", enter=False)
        set_field(page, "password", PW, enter=False)
        page.get_by_role("button", name="Log in").click()
        wait_text(page, "role: clinician as carla")
        wait_js(page, f"() => !({LABELS})().includes('password')", 60)
        wait_text(page, "login_failed", timeout_s=60)       # the audit entries, shown to the clinician
        page.screenshot(path=str(artifacts / "dashboard_account_login.png"), timeout=180000)
        page.get_by_role("button", name="Lock").click()
        wait_js(page, f"() => ({LABELS})().includes('password')", 60)
    events = [(e.event, e.actor) for e in audit.read(accounts_lab["state"] / "audit.jsonl")]
    assert ("login_failed", "carla") in events and ("login", "carla") in events and ("logout", "carla") in events


def test_demo_mode_says_so_on_the_page(tmp_path, artifacts):
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    r = Proc([sys.executable, "-c", ROUTER_SCRIPT, router])
    wait_port(port)
    dash = L.start_dashboard(router, f"dashboard.state_dir={tmp_path}")
    try:
        with L.browser() as b:
            page = L.open_page(b, dash[2] + "/?fixedDpr=0.5", 1280, 1000, scene=False)
            wait_text(page, "Demo mode: one shared passcode", timeout_s=120)
            labels = page.evaluate(LABELS)
            assert "passcode" in labels and "account" not in labels, labels
    finally:
        dash[0].stop()
        r.stop()
