"""Security of the lab configuration, against a real router process on loopback.

The router runs ``python -m services.lab.router`` with the rendered
``deploy/zenoh-lab-router.json5`` (TLS listener, user/password, default-deny ACL);
the clients use the rendered ``deploy/zenoh-lab-client-<service>.json5``.
"""
from __future__ import annotations

import json
import time

import pytest
import zenoh

from services.lab.provision import provision
from tests.lab.labnet import LabRouter

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    r = LabRouter(tmp_path_factory.mktemp("lab")).start()
    yield r
    r.stop()


def _cannot_connect(conf: zenoh.Config) -> bool:
    try:
        s = zenoh.open(conf)
    except zenoh.ZError:
        return True
    s.close()
    return False


def test_the_rendered_identity_connects(lab):
    with lab.session("planning", timeout_ms=5000) as s:
        assert s.info.routers_zid(), "connected client sees the router"


def test_client_without_credentials_cannot_connect(lab):
    assert _cannot_connect(lab.client_config("planning", drop_auth=True, timeout_ms=1500))


def test_client_with_a_wrong_password_cannot_connect(lab):
    assert _cannot_connect(lab.client_config("planning", password="not-the-password", timeout_ms=1500))


def test_password_of_another_user_does_not_work(lab):
    other = lab.secrets["passwords"]["dashboard"]
    assert _cannot_connect(lab.client_config("planning", password=other, timeout_ms=1500))


def test_unrendered_template_cannot_connect(lab):
    c = lab.client_config("dashboard", password="@PASSWORD@", timeout_ms=1500)
    assert _cannot_connect(c)


def test_plain_tcp_is_not_served(lab):
    c = lab.client_config("planning", timeout_ms=1500)
    c.insert_json5("transport/link/protocols", '["tcp", "tls"]')
    c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{lab.port}"]))
    assert _cannot_connect(c)


def test_a_router_with_a_foreign_certificate_is_refused(lab, tmp_path):
    """The client verifies the router against the lab CA: a CA made elsewhere is not trusted."""
    foreign = provision(tmp_path / "foreign", router=f"tls/localhost:{lab.port}")
    c = lab.client_config("planning", timeout_ms=1500)
    c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(foreign["dir"] / "ca.pem")))
    assert _cannot_connect(c)


# who puts what: every (user, key) pair below is tried; only the ACL's allowed ones may arrive
ATTEMPTS = {
    "acquisition": ["sensors/imu", "truth/leg", "gait/events", "plan/trajectory", "params/planning/set",
                    "status/acquisition", "status/planning", "recorder/control", "audit/acquisition",
                    "audit/dashboard"],
    "estimation": ["estimate/leg", "plan/trajectory", "params/planning/set", "sensors/imu", "status/estimation",
                   "recorder/control", "audit/estimation"],
    "prediction": ["predict/hip", "plan/trajectory", "params/prediction/set", "recorder/control"],
    "planning": ["plan/trajectory", "plan/bounds", "params/planning/set", "params/planning",
                 "estimate/leg", "status/planning", "recorder/control", "audit/planning", "audit/recorder"],
    "recorder": ["plan/trajectory", "params/planning/set", "recorder/state", "status/recorder", "recorder/control",
                 "audit/recorder"],
    "dashboard": ["params/planning/set", "params/estimation/set", "plan/trajectory", "params/planning",
                  "sensors/joints", "recorder/control", "status/dashboard", "audit/dashboard", "audit/planning",
                  "recorder/state"],
    "lab": ["status/lab", "params/planning/set", "recorder/control", "plan/trajectory", "audit/dashboard"],
}
ALLOWED = {
    ("acquisition", "sensors/imu"), ("acquisition", "truth/leg"), ("acquisition", "gait/events"),
    ("acquisition", "status/acquisition"),
    ("estimation", "estimate/leg"), ("estimation", "status/estimation"),
    ("prediction", "predict/hip"),
    ("planning", "plan/trajectory"), ("planning", "plan/bounds"), ("planning", "params/planning"),
    ("planning", "status/planning"),
    ("recorder", "recorder/state"), ("recorder", "status/recorder"),
    ("dashboard", "params/planning/set"), ("dashboard", "params/estimation/set"),
    ("dashboard", "recorder/control"), ("dashboard", "status/dashboard"),
    # each service's own audit trail only
    ("acquisition", "audit/acquisition"), ("estimation", "audit/estimation"), ("planning", "audit/planning"),
    ("recorder", "audit/recorder"), ("dashboard", "audit/dashboard"),
    ("lab", "status/lab"),
}


def test_acl_only_the_entitled_service_publishes(lab):
    got: list[tuple[str, str]] = []
    sessions = {}
    try:
        sub_s = zenoh.open(lab.client_config("recorder"))
        sessions["_sub"] = sub_s
        sub = sub_s.declare_subscriber(
            "swingsafe/sim0/**", lambda smp: got.append(tuple(smp.payload.to_bytes().decode().split("|"))))
        for user in ATTEMPTS:
            sessions[user] = zenoh.open(lab.client_config(user))
        # the subscription must have reached the router before anybody puts
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            sessions["planning"].put("swingsafe/sim0/plan/trajectory", b"planning|warmup")
            time.sleep(0.1)
            if got:
                break
        assert got, "the permitted publisher never reached the subscriber: the test cannot judge the ACL"
        got.clear()
        for user, names in ATTEMPTS.items():
            for name in names:
                sessions[user].put(f"swingsafe/sim0/{name}", f"{user}|{name}".encode())
        expected = {(u, n) for u, names in ATTEMPTS.items() for n in names if (u, n) in ALLOWED}
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not expected <= set(got):
            time.sleep(0.05)
        time.sleep(0.3)   # anything denied that was going to leak would be here by now
        sub.undeclare()
    finally:
        for s in sessions.values():
            s.close()
    assert set(got) == expected, (f"leaked: {sorted(set(got) - expected)}; "
                                 f"missing: {sorted(expected - set(got))}")


def test_only_the_service_itself_declares_its_liveliness_token(lab):
    seen: list[str] = []
    with lab.session("recorder") as watcher, lab.session("estimation") as est, lab.session("planning") as pl:
        ls = watcher.liveliness().declare_subscriber("swingsafe/sim0/alive/**",
                                                     lambda smp: seen.append(str(smp.key_expr)))
        time.sleep(0.3)
        forged = est.liveliness().declare_token("swingsafe/sim0/alive/planning")
        real = pl.liveliness().declare_token("swingsafe/sim0/alive/planning")
        own = est.liveliness().declare_token("swingsafe/sim0/alive/estimation")
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(set(seen)) < 2:
            time.sleep(0.05)
        time.sleep(0.3)
        # a forged token is denied at the router: when the real one goes, planning is gone
        seen.clear()
        real.undeclare()
        time.sleep(0.5)
        reply = [str(r.ok.key_expr) for r in watcher.liveliness().get("swingsafe/sim0/alive/**", timeout=2.0)
                 if r.ok is not None]
        forged.undeclare()
        own.undeclare()
        ls.undeclare()
    assert "swingsafe/sim0/alive/planning" not in reply, reply
    assert "swingsafe/sim0/alive/estimation" in reply, reply


# who answers queries: every identity declares a queryable on every service's params/{service}; only
# the service itself may (declare_queryable and reply are ingress-checked), and everyone may ask
QUERY_USERS = ("acquisition", "estimation", "prediction", "planning", "recorder", "dashboard", "lab")
QUERY_KEYS = ("acquisition", "estimation", "planning", "recorder", "dashboard")


def test_acl_only_the_service_itself_answers_queries_on_its_keys(lab):
    sessions = {}
    queryables = []
    try:
        for user in QUERY_USERS:
            sessions[user] = s = zenoh.open(lab.client_config(user))
            for svc in QUERY_KEYS:
                queryables.append(s.declare_queryable(
                    f"swingsafe/sim0/params/{svc}", lambda q, _u=user: q.reply(q.key_expr, _u.encode())))
        time.sleep(1.0)       # declarations reach the router
        answered: dict[tuple[str, str], set[str]] = {}
        for asker in QUERY_USERS:
            for svc in QUERY_KEYS:
                replies = sessions[asker].get(f"swingsafe/sim0/params/{svc}", timeout=3.0)
                answered[(asker, svc)] = {r.ok.payload.to_bytes().decode() for r in replies if r.ok is not None}
    finally:
        for q in queryables:
            q.undeclare()
        for s in sessions.values():
            s.close()
    for (asker, svc), who in answered.items():
        if asker == svc:
            continue            # the local queryable of the asking session answers in-process
        assert who == {svc}, f"{asker} asking params/{svc} was answered by {sorted(who)}"


def test_mtls_router_needs_a_lab_client_certificate(tmp_path):
    """provision --mtls: the router requires a client certificate of the lab CA, besides the password."""
    r = LabRouter(tmp_path / "m", mtls=True).start()
    try:
        with r.session("planning", timeout_ms=5000) as s:      # certificate and password
            assert s.info.routers_zid()
        no_cert = r.client_config("planning", timeout_ms=1500)
        no_cert.insert_json5("transport/link/tls/enable_mtls", "false")
        assert _cannot_connect(no_cert), "a client without a certificate connected to an mTLS router"
        foreign = provision(tmp_path / "foreign", mtls=True)
        alien = r.client_config("planning", timeout_ms=1500)
        alien.insert_json5("transport/link/tls/connect_certificate",
                           json.dumps(str(foreign["dir"] / "client-planning.pem")))
        alien.insert_json5("transport/link/tls/connect_private_key",
                           json.dumps(str(foreign["dir"] / "client-planning.key")))
        assert _cannot_connect(alien), "a certificate of another CA was accepted"
        other_user = r.client_config("planning", password=r.secrets["passwords"]["dashboard"], timeout_ms=1500)
        assert _cannot_connect(other_user), "the certificate alone is not enough: the password still counts"
    finally:
        r.stop()
