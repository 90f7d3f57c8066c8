"""The dashboard under attack from raw websocket clients (not the page): viser speaks msgpack over a
websocket, so a browser's "viewer" can send any message the page could, and more.

Real processes on loopback: a zenoh router, an ``estimation`` service shell (the real runtime:
verifies signed requests, owns the ``ekf.*`` tunables), and the dashboard with named accounts in
its own state folder.  A bus observer sees every ``params/*/set`` and ``recorder/control`` that
leaves the dashboard: a viewer's forged messages must produce none, while the same messages from
a clinician's connection do (positive control).
"""
from __future__ import annotations

import sys
import time
import urllib.error
import urllib.request

import msgspec
import pytest
import zenoh

from services.common import audit
from services.common.bus import zenoh_config
from tests.conftest import ROOT, ROUTER_SCRIPT, Proc, free_port, wait_port
from tests.security.viser_wire import WireClient
from tests.web.lab import SECRET, Reader
from web.auth import Accounts

pytestmark = pytest.mark.integration

PW = {"vera": "viewer-password-1", "carl": "clinician-password-1", "lena": "lockout-password-1",
      "ada": "admin-password-12", "vic": "victim-password-1"}
FIELD = "sigma_lidar_m (m)"            # ekf.sigma_lidar_m, owned by estimation


def _dashboard(router: str, state, *sets: str):
    port = free_port()
    args = [sys.executable, "-m", "services.cli", "service", "dashboard", "--connect", router,
            "--set", f"dashboard.port={port}", "--set", f"dashboard.state_dir={state}",
            "--set", "dashboard.passcode=unused-demo-passcode"]
    for s in sets:
        args += ["--set", s]
    p = Proc(args, env={"SWINGSAFE_LAB_SECRET": SECRET, "SWINGSAFE_STATE_DIR": str(state)}, cwd=ROOT)
    r = Reader(p)
    url = r.wait_for("dashboard: serving on", timeout=60).split("serving on", 1)[1].strip()
    return p, r, url


class _Steering:
    """Everything that would steer, as it crosses the bus."""

    def __init__(self, router: str):
        self.s = zenoh.open(zenoh_config("client", connect=router))
        self.got: list[tuple[str, dict]] = []
        dec = msgspec.json.Decoder(dict)
        cb = lambda smp: self.got.append((str(smp.key_expr), dec.decode(smp.payload.to_bytes())))  # noqa: E731
        self.subs = [self.s.declare_subscriber("swingsafe/*/params/*/set", cb),
                     self.s.declare_subscriber("swingsafe/*/recorder/control", cb)]

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.s.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    state = tmp_path_factory.mktemp("state")
    acc = Accounts(state)
    acc.add("vera", PW["vera"], "viewer")
    acc.add("carl", PW["carl"], "clinician")
    acc.add("ada", PW["ada"], "admin")
    acc.add("vic", PW["vic"], "clinician")
    port = free_port()
    router = f"tcp/127.0.0.1:{port}"
    procs = [Proc([sys.executable, "-c", ROUTER_SCRIPT, router])]
    wait_port(port)
    steer = None
    try:
        est = Proc([sys.executable, "-m", "tests.web.param_node", router, "estimation"],
                   env={"SWINGSAFE_LAB_SECRET": SECRET, "SWINGSAFE_STATE_DIR": str(state)}, cwd=ROOT)
        procs.append(est)
        dash = _dashboard(router, state, "dashboard.max_login_failures=3", "dashboard.lockout_s=600",
                          "dashboard.trusted_proxies=127.0.0.1")
        procs.append(dash[0])
        steer = _Steering(router)
        yield {"router": router, "state": state, "url": dash[2], "dash": dash, "steer": steer}
    finally:
        if steer is not None:
            steer.close()
        for p in reversed(procs):
            p.stop()


def _role(c: WireClient) -> str:
    return next((w.get("_markdown", "") for w in c.widgets().values() if str(w.get("_markdown", "")).startswith("role:")),
                "")


def _wait(pred, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _login(c: WireClient, name: str, password: str) -> str:
    c.set(c.find("account", "GuiText"), value=name)
    c.set(c.find("password", "GuiText"), value=password)
    before = _role(c)
    c.click(c.find("Log in", "GuiButton"))
    return _wait(lambda: _role(c) != before and _role(c), what=f"login of {name}")


def _client(url: str, forwarded_for: str | None = None) -> WireClient:
    c = WireClient(url, headers={"X-Forwarded-For": forwarded_for} if forwarded_for else None)
    c.hello()
    c.find(FIELD, "GuiText", timeout=60)      # its controls are built (tuning comes last)
    return c


def test_a_viewer_changes_nothing_with_forged_messages(lab):
    url, steer = lab["url"], lab["steer"]
    carl = _client(url, "10.1.0.1")
    vera = _client(url, "10.1.0.2")
    anon = _client(url, "10.1.0.3")
    try:
        assert "**clinician**" in _login(carl, "carl", PW["carl"])
        assert "viewer" in _login(vera, "vera", PW["vera"])
        steer.got.clear()
        for c in (vera, anon):
            w = c.widgets()
            by_label = {v.get("label"): u for u, v in w.items() if v.get("label")}
            c.set(by_label[FIELD], value="0.05")                              # a tunable number
            c.set(by_label["use_lidar"], value=False)                          # a tunable checkbox
            c.set(by_label["session name"], value="forged")
            c.click(by_label["Start recording"])
            c.click(by_label["Stop recording"])
            c.set(by_label["rig"], value="sim1")
            c.set(by_label["recording"], value="../../etc/passwd")
            c.click(by_label["Open (clinician)"])
            c.set(by_label["rig time (s)"], value=0.5)
            c.click(by_label["Revoke account"])
            # props a page never sends: re-enable and re-label, then use, its own controls
            c.set(by_label["Start recording"], disabled=False, visible=True, label="Start recording")
            c.click(by_label["Start recording"])
        # the clinician's widget ids, sent on the viewer's connection: viser routes a client's messages
        # to that client's own widgets only, so these reach nothing
        for label in (FIELD, "Start recording"):
            vera.set(carl.find(label), value="0.07" if label == FIELD else True)
        time.sleep(2.0)                                    # > the tuning debounce (0.4 s) and a tick
        assert steer.got == [], f"a viewer's forged messages reached the bus: {steer.got}"
        assert "viewer" in _role(vera) and "viewer" in _role(anon)
        # positive control: the same message on the clinician's connection is signed and sent
        carl.set(carl.find(FIELD), value="0.04")
        got = _wait(lambda: [m for k, m in steer.got if k.endswith("params/estimation/set")], what="carl's request")
        assert got[0]["key"] == "ekf.sigma_lidar_m" and got[0]["value"] == 0.04 and got[0]["target"] == "estimation"
        assert got[0]["session"].startswith("carl#") and got[0]["signature"]
        refused = _wait(lambda: [e for e in audit.read(lab["state"] / "audit.jsonl")
                                 if e.event == "param_set" and not e.ok and e.actor == "vera"], what="audit")
        assert refused[0].address == "10.1.0.2" and "clinician role" in refused[0].reason
        applied = _wait(lambda: [e for e in audit.read(lab["state"] / "audit.jsonl")
                                 if e.event == "param_set" and e.ok and e.source == "estimation"], what="applied")
        assert applied[0].new == 0.04 and applied[0].old != 0.04 and "carl#" in applied[0].actor
        recs = [e for e in audit.read(lab["state"] / "audit.jsonl") if e.event.startswith("record_")]
        assert recs and all(not e.ok for e in recs), "forged recording clicks audited as refused"
    finally:
        for c in (carl, vera, anon):
            c.close()


def _http(url: str, headers: dict) -> int:
    req = urllib.request.Request(url, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def test_origin_and_host_checks_in_the_handshake(lab):
    url = lab["url"]
    hostport = url.split("//", 1)[1].rstrip("/")
    port = hostport.rsplit(":", 1)[1]
    for origin in ("http://evil.example", "null", f"http://evil.example:{port}", f"https://{hostport}.evil"):
        with pytest.raises(Exception, match="403"):
            WireClient(url, origin=origin)
    # DNS rebinding: a foreign name that resolves to us, same-origin with itself; refused by Host
    with pytest.raises(Exception, match="403"):
        WireClient(url, origin=f"http://rebind.example:{port}", host="rebind.example")
    with pytest.raises(Exception, match="403"):      # two Host headers: which one would a proxy have checked?
        WireClient(url, headers={"Host": f"rebind.example:{port}"})
    assert _http(url, {"Host": f"rebind.example:{port}"}) == 403, "the page itself is refused too"
    assert _http(url, {}) == 200
    ok = WireClient(url, origin=f"http://{hostport}")            # the page's own origin
    ok.hello()
    ok.find("Clinician", "GuiFolder")
    ok.close()
    refusals = [e for e in audit.read(lab["state"] / "audit.jsonl") if e.event == "origin_refused"]
    assert refusals and "Origin" in refusals[0].reason


def test_lockout_survives_reconnects_and_a_restart(tmp_path_factory, lab):
    """Per account: three browsers from three addresses guess; the right password then fails too,
    from a fourth, after a reconnect, and after the dashboard restarts (lockout.json)."""
    state = tmp_path_factory.mktemp("state-lockout")
    Accounts(state).add("lena", PW["lena"], "clinician")
    sets = ("dashboard.max_login_failures=3", "dashboard.lockout_s=600", "dashboard.trusted_proxies=127.0.0.1")
    dash = _dashboard(lab["router"], state, *sets)
    try:
        for i in range(3):
            c = _client(dash[2], f"10.2.0.{i}")
            msg = _login(c, "lena", "wrong-guess-123")
            c.close()
        assert "locked out" in msg
        c = _client(dash[2], "10.2.0.9")
        assert "locked out" in _login(c, "lena", PW["lena"]), "reconnected, other address: still locked"
        c.close()
    finally:
        dash[0].stop()
    dash = _dashboard(lab["router"], state, *sets)
    try:
        c = _client(dash[2], "10.2.0.10")
        assert "locked out" in _login(c, "lena", PW["lena"]), "after a restart: still locked"
        c.close()
    finally:
        dash[0].stop()
    evs = [(e.event, e.address) for e in audit.read(state / "audit.jsonl") if e.actor == "lena"]
    assert ("lockout", "10.2.0.2") in evs and evs.count(("login_failed", "10.2.0.0")) == 1
    assert not any(ev == "login" for ev, _ in evs)


def test_only_an_admin_revokes_and_the_session_ends_at_once(lab):
    url = lab["url"]
    ada, carl, vic = _client(url, "10.3.0.1"), _client(url, "10.3.0.2"), _client(url, "10.3.0.3")
    try:
        assert "**admin**" in _login(ada, "ada", PW["ada"])
        assert "**clinician**" in _login(carl, "carl", PW["carl"])
        assert "**clinician**" in _login(vic, "vic", PW["vic"])
        acc_md = _wait(lambda: next((w.get("_markdown") for w in ada.widgets().values()
                                     if str(w.get("_markdown", "")).startswith("**accounts**")), ""), what="list")
        assert "vic (clinician)" in acc_md and "ada (admin)" in acc_md
        # a clinician's forged revoke: its widgets exist (hidden) on its own connection; refused
        carl.set(carl.find("revoke account", "GuiText"), value="vic")
        carl.click(carl.find("Revoke account", "GuiButton"))
        time.sleep(1.0)
        assert "**clinician**" in _role(vic), "a clinician revoked an account"
        ada.set(ada.find("revoke account", "GuiText"), value="vic")
        ada.click(ada.find("Revoke account", "GuiButton"))
        assert "account revoked" in _wait(lambda: "revoked" in _role(vic) and _role(vic), what="vic logged out")
        assert Accounts(lab["state"]).role("vic") is None
    finally:
        for c in (ada, carl, vic):
            c.close()
    revokes = [(e.actor, e.ok, e.key) for e in audit.read(lab["state"] / "audit.jsonl") if e.event == "user_revoke"]
    assert ("carl", False, "vic") in revokes and ("ada", True, "vic") in revokes
    ended = [e for e in audit.read(lab["state"] / "audit.jsonl") if e.event == "session_ended" and e.actor == "vic"]
    assert ended and ended[0].reason == "account revoked" and ended[0].address == "10.3.0.3"
