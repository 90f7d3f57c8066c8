"""A well-formed `params/*` request that is unauthorised or out of range changes nothing.

Real processes on loopback: the lab router (TLS, users, ACL) and `swingsafe service planning`
as its client with the lab secret; requests come from the dashboard's and other users'
sessions; the value in force is read back from the planner's own queryable.
"""
from __future__ import annotations

import sys
import threading
import time

import msgspec
import pytest

from schemas.messages import ParamSet, ParamState
from services.common import auth
from tests.conftest import Proc
from tests.lab.labnet import LabRouter

pytestmark = pytest.mark.integration

KEY = "planner.buffer_deg"
SET = "swingsafe/sim0/params/planning/set"
STATE = "swingsafe/sim0/params/planning"


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    r = LabRouter(tmp_path_factory.mktemp("lab")).start()
    d = r.dir
    svc = Proc([sys.executable, "-m", "services.cli", "service", "planning", "--config", "deploy/lab-client.toml",
                "--set", f"bus.config_file={d / 'zenoh-lab-client-planning.json5'}"],
               env={"SWINGSAFE_LAB_SECRET": r.secrets["lab_secret"]})
    try:
        yield r, svc
    finally:
        svc.stop()
        r.stop()


def _current(session, timeout_s: float = 10.0) -> dict:
    dec = msgspec.json.Decoder(ParamState)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for rep in session.get(STATE, timeout=2.0):
            if rep.ok is not None:
                return dec.decode(rep.ok.payload.to_bytes()).values
        time.sleep(0.2)
    raise AssertionError("the planner's params queryable never answered")


def test_unauthorised_or_out_of_range_requests_change_nothing(lab):
    router, svc = lab
    secret = router.secrets["lab_secret"].encode()
    acks: dict[str, dict] = {}
    log: list[tuple[str, bool, str]] = []
    ev = threading.Event()
    dec = msgspec.json.Decoder(ParamState)

    def on_state(smp):
        st = dec.decode(smp.payload.to_bytes())
        if st.ack is not None:
            acks[st.ack.request_id] = {"ok": st.ack.ok, "reason": st.ack.reason}
            log.append((st.ack.request_id, st.ack.ok, st.ack.reason))
            ev.set()

    with router.session("recorder") as obs, router.session("dashboard") as dash, \
            router.session("estimation") as est:
        sub = obs.declare_subscriber(STATE, on_state)
        before = _current(obs, timeout_s=30.0)
        assert before[KEY] == 5.0, svc.output()
        enc = msgspec.json.encode
        now = time.time()
        tries = {
            "unsigned": (dash, ParamSet(request_id="r-unsigned", key=KEY, value=9.0, issued_at=now)),
            "wrong-secret": (dash, auth.make_request(KEY, 9.0, b"not-the-lab-secret")),
            "out-of-range": (dash, auth.make_request(KEY, 99.0, secret)),
            "not-tunable": (dash, auth.make_request("planner.n_samples", 30, secret)),
            "stale": (dash, auth.make_request(KEY, 9.0, secret, now=now - 3600)),
            "wrong-type": (dash, auth.make_request(KEY, "nine", secret)),
            # a valid signature, but from a service the ACL does not let steer: never delivered
            "acl": (est, auth.make_request(KEY, 9.0, secret)),
        }
        for _name, (sess, req) in tries.items():
            sess.put(SET, enc(req))
        want = {req.request_id for n, (s, req) in tries.items() if n != "acl"}
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not want <= set(acks):
            time.sleep(0.05)
        time.sleep(0.5)
        assert want <= set(acks), f"no ack for {want - set(acks)}"
        for name, (_s, req) in tries.items():
            if name == "acl":
                assert req.request_id not in acks, "the ACL let a non-dashboard user's request through"
            else:
                assert acks[req.request_id]["ok"] is False, (name, acks[req.request_id])
                assert acks[req.request_id]["reason"], name
        assert "unsigned" in acks["r-unsigned"]["reason"]
        assert _current(obs) == before, "a refused request changed a value"

        # positive control, then a replay of an accepted request changes nothing either
        a = auth.make_request(KEY, 6.0, secret)
        b = auth.make_request(KEY, 7.5, secret)
        dash.put(SET, enc(a))
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and a.request_id not in acks:
            time.sleep(0.05)
        dash.put(SET, enc(b))
        while time.monotonic() < deadline + 5 and b.request_id not in acks:
            time.sleep(0.05)
        assert acks[a.request_id]["ok"] and acks[b.request_id]["ok"], acks
        n = len(log)
        dash.put(SET, enc(a))        # replay
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(log) == n:
            time.sleep(0.05)
        after = _current(obs)
        sub.undeclare()
    assert after[KEY] == 7.5, after[KEY]
    assert {k: v for k, v in after.items() if k != KEY} == {k: v for k, v in before.items() if k != KEY}
    replay = log[n:]
    assert replay and replay[0][0] == a.request_id and replay[0][1] is False and "replayed" in replay[0][2], replay
