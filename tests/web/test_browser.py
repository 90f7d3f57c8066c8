"""The dashboard in headless Debian Chromium, against a synthetic lab over a real zenoh router.

Screenshots go to tests/artifacts/ (git-ignored).
"""
from __future__ import annotations

import json
import signal
import statistics
import time

import pytest

from schemas.messages import ParamSet, ParamState
from services.common.config import registry
from services.common.mcap_io import read_messages, read_metadata
from web.tuning import fmt
from tests.web import lab as L
from tests.web import synth

# a software-rendered page on this shared 2-core machine can take minutes per step: generous deadlines
pytestmark = [pytest.mark.browser, pytest.mark.integration, pytest.mark.timeout(1200)]

UPLOT_DATA = """() => {
  const tp = (window.__viserTestpoints || {}).uplots || {};
  const out = {};
  for (const [k, v] of Object.entries(tp)) {
    const c = v.chart;
    out[c.root.querySelector('.u-title') ? c.root.querySelector('.u-title').textContent : k] = {
      n: c.data[0].length, creates: v.createCount,
      series: c.data.slice(1).map(a => Array.from(a).filter(x => x !== null && Number.isFinite(x)).length),
      sums: c.data.slice(1).map(a => Array.from(a).filter(x => x !== null && Number.isFinite(x)).reduce((s, x) => s + x, 0)),
    };
  }
  return out;
}"""


def _input(page, label: str):
    """The input of a viser GUI row by its label (text inputs' labels do not point at their input)."""
    tag = "ss" + "".join(c if c.isalnum() else "_" for c in label)
    found = page.evaluate("""([label, tag]) => {
      const ls = [...document.querySelectorAll('label')].filter(l => l.textContent.trim() === label);
      if (!ls.length) return false;
      const l = ls[ls.length - 1];
      const el = document.getElementById(l.htmlFor) ||
                 l.closest('.mantine-Flex-root').querySelector('input, textarea');
      if (!el) return false;
      el.setAttribute('data-ss-field', tag); return true; }""", [label, tag])
    assert found, f"no input labelled {label!r}"
    return page.locator(f'[data-ss-field="{tag}"]')


def set_field(page, label: str, value: str, enter: bool = True) -> None:
    el = _input(page, label)
    el.fill(value)
    if enter:
        el.press("Enter")


def unlock(page, passcode: str = L.PASSCODE) -> None:
    set_field(page, "passcode", passcode, enter=False)
    page.get_by_role("button", name="Unlock clinician role").click()


def dismiss_webgl_notice(page) -> None:
    """viser warns once about software WebGL (this headless machine has no GPU); close the toast so
    screenshots show the scene under it.  It may not have appeared yet or at all: nothing to do then."""
    page.evaluate("""() => { for (const n of document.querySelectorAll('.mantine-Notification-root')) {
        if (!n.textContent.includes('WebGL')) continue;
        const b = n.querySelector('button'); if (b) b.click(); } }""")


def est_t(page) -> float:
    return float(page.locator("#ss-est").get_attribute("data-t"))


def wait_js(page, expr: str, timeout_s: float = 90.0, arg=None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = page.evaluate(expr, arg) if arg is not None else page.evaluate(expr)
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {expr}")


def wait_text(page, text: str, timeout_s: float = 90.0) -> None:
    page.get_by_text(text, exact=False).first.wait_for(timeout=timeout_s * 1000)


def mid_swing(page, timeout_s: float) -> dict | None:
    """The panels' data once the page shows the middle of a swing (the synthetic gait is a function of
    rig time; then every panel has measured data, a forecast and a plan), or None by the deadline.  A
    starved page lags, so this polls what the page shows rather than the clock."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        phase, _, swing_t, *_ = synth.gait(est_t(page))
        if phase == "swing" and 0.2 <= swing_t <= 0.32:
            return page.evaluate(UPLOT_DATA)
        time.sleep(0.02)
    return None


def test_page_renders_scene_and_live_panels(synthlab, artifacts):
    with L.browser() as b:
        # the panels are checked with the 3-D view hidden (a page drawing software WebGL on a loaded
        # machine answers in seconds, and can miss a 0.1 s window), then shown for the screenshot
        page = L.open_page(b, synthlab["url"] + "/?fixedDpr=0.5", 1280, 1000, scene=False)
        assert page.locator("canvas").count() >= 1, "the 3-D scene renders into a canvas"
        wait_js(page, "() => Object.keys((window.__viserTestpoints||{}).uplots||{}).length >= 4", 180)
        first = mid_swing(page, 180)
        assert first is not None, "the page never showed the middle of a swing"
        t1 = est_t(page)
        L.show_scene(page)
        dismiss_webgl_notice(page)
        mid_swing(page, 60)            # best effort: the screenshot in the middle of a swing too
        page.screenshot(path=str(artifacts / "dashboard_live.png"), timeout=180000)
        # the page keeps following the rig (however slowly a starved page draws)
        t2 = float(wait_js(page, "(t1) => { const t = parseFloat(document.getElementById('ss-est').dataset.t);"
                                 " return t > t1 + 0.5 && t; }", 180, t1))
        second = page.evaluate(UPLOT_DATA)
    assert set(first) == {"knee angle (deg) vs swing time", "ankle angle (deg) vs swing time",
                          "thigh angle (deg) vs swing time", "hip height (m) vs swing time"}
    knee, ankle = first["knee angle (deg) vs swing time"], first["ankle angle (deg) vs swing time"]
    # knee/ankle: toe & heel bounds, regions, planned spline, measured angle all have values
    assert knee["series"][0] > 0 and knee["series"][2] > 0, "toe lower bound and heel lower bound drawn"
    assert knee["series"][4] > 0, "a chosen (green) region drawn"
    assert knee["series"][-3] > 5 and knee["series"][-1] > 5, "planned spline and measured knee drawn"
    assert ankle["series"][-3] > 5 and ankle["series"][-2] > 5, "planned and min-jerk ankle drawn"
    for name in ("thigh angle (deg) vs swing time", "hip height (m) vs swing time"):
        s = first[name]["series"]
        assert s[0] > 5, "measured so far"
        assert 1 <= s[1] <= 10, f"at most the last 10 conditioning samples are marked, got {s[1]}"
        assert s[2] > 5 and s[3] > 5 and s[4] > 5, "forecast mean and ±2σ band"
    assert t2 > t1, "the estimate on the page advances"
    assert first != second, "panel data change over time"
    assert all(v["creates"] == 1 for v in second.values()), "data updates never rebuild a chart"


def collect(page, limit_s: float = 180.0) -> tuple[list, float]:
    """At least 6 s and 10 page updates (up to ``limit_s``) of the page's latency samples."""
    page.evaluate("() => window.__lat.splice(0)")
    t_start = time.monotonic()
    time.sleep(6.0)
    while page.evaluate("() => window.__lat.length") < 10 and time.monotonic() - t_start < limit_s:
        time.sleep(0.5)
    return page.evaluate("() => window.__lat.splice(0)"), time.monotonic() - t_start


def _stats(lat: list, span: float) -> dict:
    if not lat:
        return {"samples": 0}
    page_ms = sorted(1e3 * x[0] for x in lat)
    recv_ms = sorted(1e3 * x[1] for x in lat)
    sent_ms = sorted(1e3 * x[2] for x in lat)
    p = lambda v, q: v[min(len(v) - 1, int(q * len(v)))]  # noqa: E731
    return {"updates_per_s": len(lat) / span, "samples": len(lat),
            "page_ms": {"p50": p(page_ms, 0.5), "p95": p(page_ms, 0.95), "p99": p(page_ms, 0.99), "max": page_ms[-1]},
            "to_dashboard_ms": {"p50": p(recv_ms, 0.5), "p95": p(recv_ms, 0.95), "p99": p(recv_ms, 0.99)},
            "to_send_ms": {"p50": p(sent_ms, 0.5), "p95": p(sent_ms, 0.95), "p99": p(sent_ms, 0.99)}}


def test_latency_estimate_to_page(synthlab, artifacts):
    """estimate/leg → page: the synthetic lab publishes rig time t = wall − t0; the page records when
    each new t appears in the DOM (MutationObserver) against its own wall clock (same machine)."""
    t0 = synthlab["t0"]
    with L.browser() as b:
        # first with the 3-D view hidden: the path to the page (bus, dashboard, websocket, the page's
        # message loop) without software WebGL's frame time, which a loaded machine makes seconds long
        page = L.open_page(b, synthlab["url"] + "/?fixedDpr=0.25", 1000, 700, scene=False)
        page.evaluate("""(t0) => {
          window.__lat = []; let last = null;
          const obs = new MutationObserver(() => {
            const e = document.getElementById('ss-est'); if (!e) return;
            const t = parseFloat(e.dataset.t); if (!Number.isFinite(t) || t === last) return;
            last = t;
            const now = (performance.timeOrigin + performance.now()) / 1000;
            window.__lat.push([now - t0 - t, parseFloat(e.dataset.recv) - t0 - t, parseFloat(e.dataset.sent) - t0 - t]);
          });
          obs.observe(document.body, {subtree: true, childList: true, characterData: true, attributes: true});
        }""", t0)
        # a page that has just connected first works through what queued while it loaded
        wait_js(page, "() => window.__lat.length > 0 && window.__lat[window.__lat.length - 1][0] < 0.5", 180)
        lat, span = collect(page)
        # the same with the 3-D view drawn (software WebGL here): recorded if the page keeps up at all
        L.show_scene(page)
        try:
            wait_js(page, "() => window.__lat.length > 0 && window.__lat[window.__lat.length - 1][0] < 0.5", 60)
            drawn, drawn_span = collect(page, 60)
        except AssertionError:
            drawn, drawn_span = [], 0.0
    assert len(lat) >= 3, f"the page should see the estimate advance; saw {len(lat)} updates in {span:.0f} s"
    # what the header says is causally ordered: published (t0 + t) ≤ received by the dashboard ≤ sent to
    # the page ≤ seen by the page (one clock; 2 ms for the rounding of t and wall times)
    for page_s, recv_s, sent_s in lat + drawn:
        assert -0.002 <= recv_s <= sent_s + 0.002 and sent_s <= page_s + 0.002, (page_s, recv_s, sent_s)
    res = {"load_avg_1min": float(open("/proc/loadavg").read().split()[0]),
           "scene_hidden": _stats(lat, span), "scene_drawn": _stats(drawn, drawn_span)}
    (artifacts / "latency.json").write_text(json.dumps(res, indent=1))
    # Recorded, not judged (a timing never decides a test here): on this shared 2-core machine a
    # software-rendered Chromium is often starved.  bench/bench_web.py measures it properly against
    # the real lab, with and without three browsers.
    print("latency estimate/leg → page:", res)


def test_3d_view_switch_is_per_browser_and_keeps_the_page_live(synthlab):
    """A browser on a machine without graphics acceleration (or the rig's own) can stop drawing the
    3-D scene; the header, panels and status stay live; other browsers keep their scene.  (The test's
    own hiding, an inline style, is lifted only while the dashboard's rule is in force: a page drawing
    software WebGL here can stop answering for minutes.)"""
    hidden = """() => { const w = [...document.querySelectorAll('canvas')].map(c => c.closest('div[style*="z-index: 0"]'))
                   .find(Boolean); return w ? getComputedStyle(w).display === 'none' : null; }"""
    rule = "() => [...document.querySelectorAll('style')].some(s => s.textContent.includes('> div > div > canvas'))"
    with L.browser() as br:
        page = L.open_page(br, synthlab["url"] + SMALL, 1000, 700, scene=False)
        other = L.open_page(br, synthlab["url"] + SMALL, 1000, 700, scene=False)
        assert not page.evaluate(rule)
        page.get_by_text("3-D view", exact=True).click()       # the checkbox's label: off
        wait_js(page, rule, 180)
        assert page.evaluate(L.SCENE_JS, True)                   # lift the test's own hiding...
        assert page.evaluate(hidden) is True, "...the dashboard's rule hides the 3-D view"
        t1 = est_t(page)
        wait_js(page, "(t1) => parseFloat(document.getElementById('ss-est').dataset.t) > t1 + 0.5", 180, t1)
        assert not other.evaluate(rule), "the other browser is not told to hide its scene"
        assert page.evaluate(L.SCENE_JS, False)
        page.get_by_text("3-D view", exact=True).click()       # on again
        wait_js(page, f"() => !({rule})()", 180)


# ---------------------------------------------------------------------- tuning
def query_state(router: str, service: str) -> ParamState:
    import msgspec
    import zenoh

    from services.common.bus import zenoh_config

    with zenoh.open(zenoh_config("client", connect=router)) as s:
        for _ in range(3):
            for r in s.get(f"swingsafe/sim0/params/{service}", timeout=3.0):
                if r.ok is not None:
                    return msgspec.json.decode(r.ok.payload.to_bytes(), type=ParamState)
    raise AssertionError(f"no ParamState from {service}")


def open_tuning(page, service: str = "estimation") -> None:
    import re

    page.get_by_text("Live tuning", exact=True).click()
    page.get_by_text(re.compile(rf"^{service} \(\d+\)$")).click()


def field_value(page, label: str) -> str:
    return _input(page, label).input_value()


KEY, LABEL = "ekf.sigma_lidar_m", "sigma_lidar_m (m)"
D0 = registry()[KEY].default              # the value in force at start (the service's default)
V1 = 0.02 if D0 != 0.02 else 0.03         # a valid change
S0, S1 = fmt(D0), fmt(V1)
SMALL = "/?fixedDpr=0.25"  # viser's own setting: render the 3-D view at low resolution (software WebGL here)


def test_param_change_needs_passcode_and_shows_value_in_force(synthlab, artifacts):
    router = synthlab["router"]
    assert query_state(router, "estimation").values[KEY] == D0
    requests: list[ParamSet] = []
    with L.bus(router) as b, L.browser() as br:
        b.subscribe("params/estimation/set", requests.append)
        page = L.open_page(br, synthlab["url"] + SMALL, 1000, 700, scene=False)
        open_tuning(page)
        wait_js(page, "(l) => [...document.querySelectorAll('label')].some(x => x.textContent.trim() === l)",
                15, LABEL)
        # 1. a viewer's change is refused on the server: nothing is published, nothing changes
        set_field(page, LABEL, S1)
        wait_text(page, "refused — the clinician passcode is needed")
        b.poll(0.5)
        assert requests == [], "no parameter request may leave the dashboard for a viewer"
        assert query_state(router, "estimation").values[KEY] == D0
        wait_value(page, LABEL, S0)   # the field goes back to the value in force
        # 2. the passcode field shows discs, like a password field (viser has none: see
        #    web.dashboard.masked_field_css); only that field; and a wrong passcode does not help
        set_field(page, "passcode", "not-the-passcode", enter=False)
        code = _input(page, "passcode")
        masked = "(e) => getComputedStyle(e).webkitTextSecurity"
        assert code.evaluate(masked) == "disc", "the passcode is obscured"
        assert code.input_value() == "not-the-passcode", "it holds what was typed (checked on the server)"
        assert _input(page, LABEL).evaluate(masked) in ("none", ""), "other fields are not obscured"
        code.scroll_into_view_if_needed()
        dismiss_webgl_notice(page)
        L.show_scene(page)
        page.screenshot(path=str(artifacts / "dashboard_passcode_masked.png"), timeout=180000)
        L.show_scene(page, False)
        page.get_by_role("button", name="Unlock clinician role").click()
        wait_text(page, "wrong passcode")
        wait_value(page, "passcode", "")   # cleared after each attempt
        # 3. the clinician's change is signed, applied by the service and acknowledged
        unlock(page)
        wait_text(page, "role: clinician")
        wait_js(page, "() => ![...document.querySelectorAll('label')].some(x => x.textContent.trim() === 'passcode')", 30)
        set_field(page, LABEL, S1)
        wait_text(page, f"applied by estimation, in force {S1}")
        b.poll(0.3)
        assert len(requests) == 1 and requests[0].key == KEY and requests[0].signature
        assert query_state(router, "estimation").values[KEY] == V1
        # 4. a value the service refuses shows the service's reason; the value in force stays
        set_field(page, LABEL, "5")
        wait_text(page, "refused by estimation")
        wait_text(page, "is not allowed")
        assert query_state(router, "estimation").values[KEY] == V1
        wait_value(page, LABEL, S1)
        page.get_by_text("refused by estimation", exact=False).last.scroll_into_view_if_needed()
        dismiss_webgl_notice(page)
        L.show_scene(page)
        page.screenshot(path=str(artifacts / "dashboard_tuning_refused.png"), timeout=180000)
        page.close()
        # 5. another browser (a viewer) sees the value in force
        other = L.open_page(br, synthlab["url"] + SMALL, 1000, 700, scene=False)
        open_tuning(other)
        wait_value(other, LABEL, S1)
        other.close()
    # restore for the other tests
    from services.common import auth
    with L.bus(router) as b:
        pub = b.publisher("params/estimation/set")
        pub.put(auth.make_request(KEY, D0, L.SECRET.encode()))
        b.poll(0.3)
    assert query_state(router, "estimation").values[KEY] == D0


def wait_value(page, label: str, value: str, timeout_s: float = 90.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if field_value(page, label) == value:
            return
        time.sleep(0.1)
    assert field_value(page, label) == value


# ---------------------------------------------------------------------- recording
def test_recording_started_from_the_page(synthlab, artifacts):
    rec_dir = synthlab["rec_dir"]
    before = set(rec_dir.rglob("*.mcap"))
    with L.browser() as br:
        page = L.open_page(br, synthlab["url"] + SMALL, 1000, 700, scene=False)
        page.get_by_text("Recording", exact=True).click()
        page.get_by_role("button", name="Start recording").click()
        wait_text(page, "refused — the clinician passcode is needed to record")
        time.sleep(0.5)
        assert set(rec_dir.rglob("*.mcap")) == before, "a viewer cannot start a recording"
        unlock(page)
        wait_text(page, "role: clinician")
        set_field(page, "session name", "pytest_walk", enter=False)
        set_field(page, "notes", "started from the page", enter=False)
        time.sleep(0.3)
        page.get_by_role("button", name="Start recording").click()
        wait_text(page, "● recording pytest_walk")
        time.sleep(2.5)
        page.get_by_role("button", name="Stop recording").click()
        wait_text(page, "not recording; last saved")      # the Recording folder follows the recorder
        dismiss_webgl_notice(page)
        L.show_scene(page)
        page.screenshot(path=str(artifacts / "dashboard_recording.png"), timeout=180000)
    new = set(rec_dir.rglob("*.mcap")) - before
    assert len(new) == 1, f"one recording: {new}"
    path = new.pop()
    names = {name for _, name, _, _ in read_messages(path, decode=False)}
    for t in ("estimate/batch", "truth/batch", "predict/hip", "plan/trajectory", "plan/bounds", "gait/events"):
        assert t in names, f"{t} missing from {path.name}: {sorted(names)}"
    assert any(n.startswith("status/") for n in names)
    meta = json.dumps(read_metadata(path))
    assert "pytest_walk" in meta and "started from the page" in meta


# ---------------------------------------------------------------------- health
def _level(page, service: str) -> str | None:
    return page.evaluate("(s) => { const r = document.querySelector(`tr[data-service='${s}']`);"
                         " return r ? r.dataset.level : null; }", service)


WATCH = """(s) => { window.__lv = []; let last = null; new MutationObserver(() => {
    const r = document.querySelector(`tr[data-service='${s}']`); if (!r) return;
    const why = r.lastElementChild.textContent.trim();
    const key = r.dataset.level + '|' + why.slice(0, 12);      // a new level, or a new kind of reason
    if (key === last) return; last = key;
    const at = parseFloat(r.dataset.since);
    window.__lv.push([Date.now() / 1000, r.dataset.level, at, why]);
  }).observe(document.body, {subtree: true, childList: true, attributes: true}); }"""


def _wait_level(page, service: str, level: str, since: float, timeout_s: float,
                reason: str | None = None) -> tuple[float, float, str]:
    """(server-side, on-page) seconds from ``since`` (wall) until ``service`` shows ``level``: when the
    dashboard decided (the row's data-since), and when this page showed it; and the row's reason."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for now, lv, at, why in page.evaluate("() => window.__lv"):
            if lv == level and at >= since and (reason is None or reason in why):
                return at - since, now - since, why
        time.sleep(0.1)
    raise AssertionError(f"{service} not {level} within {timeout_s} s since {since:.3f} (is {_level(page, service)}); "
                         f"seen {page.evaluate('() => window.__lv')}")


def test_stale_and_killed_service_turn_red(synthlab, artifacts):
    node = L.start_node("tests.web.param_node", synthlab["router"], "prediction")
    try:
        with L.browser() as br:
            page = L.open_page(br, synthlab["url"] + SMALL, 1000, 700, scene=False)
            page.evaluate(WATCH, "prediction")
            _wait_level(page, "prediction", "ok", 0.0, 180)
            # frozen: the liveliness token stays, the heartbeat goes stale
            t = time.time()
            node[0].p.send_signal(signal.SIGSTOP)
            stale = _wait_level(page, "prediction", "dead", t, 180, "stale (last heartbeat")
            node[0].p.send_signal(signal.SIGCONT)
            _wait_level(page, "prediction", "ok", time.time(), 180)
            # killed: the token goes with the process
            t = time.time()
            node[0].p.send_signal(signal.SIGKILL)
            dead = _wait_level(page, "prediction", "dead", t, 180, "liveliness token gone")
            color = page.evaluate("() => getComputedStyle(document.querySelector(\"tr[data-service='prediction']\")).color")
            dismiss_webgl_notice(page)
            L.show_scene(page)
            page.screenshot(path=str(artifacts / "dashboard_service_dead.png"), timeout=180000)
    finally:
        node[0].stop()
    res = {"stale_server_s": stale[0], "stale_page_s": stale[1], "killed_server_s": dead[0], "killed_page_s": dead[1],
           "load_avg_1min": float(open("/proc/loadavg").read().split()[0])}
    (artifacts / "health_delays.json").write_text(json.dumps(res, indent=1))
    # the delays are recorded, not judged (the server decides at runtime.stale_after_s = 1 s of silence,
    # or when the liveliness token goes; a starved page shows it later): what is judged is the behaviour
    print("red after:", res)
    assert color == "rgb(208, 0, 0)"   # and _wait_level found each red row with its reason: stale, then token gone
