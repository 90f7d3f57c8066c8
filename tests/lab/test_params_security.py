"""Steering requests under attack, against real processes: nothing unauthorised or hostile changes anything.

Real processes on loopback: the lab router (TLS, users, ACL), the real ``planning`` and ``recorder``
services and service shells (the real runtime, no algorithm) for acquisition, estimation and
prediction, each a client with its own Zenoh user and **only its own request key**
(``service-key-<service>`` from provision; no lab secret).  Requests come from the dashboard's
user (the only one the ACL lets steer) signed by the test, which holds the lab secret; values in
force are read back from each service's own queryable; every refusal must be in the audit log
(``audit.jsonl`` of the shared state folder) with its reason.
"""
from __future__ import annotations

import sys
import time

import msgspec
import pytest
import zenoh

from schemas.messages import ParamSet, ParamState
from services.common import audit, auth
from services.common.config import registry
from tests.conftest import ROOT, Proc
from tests.lab.labnet import LabRouter
from tests.web.lab import Reader

pytestmark = pytest.mark.integration

KEY = "planner.buffer_deg"
SET = "swingsafe/sim0/params/{}/set"
STATE = "swingsafe/sim0/params/{}"
SHELLS = ("acquisition", "estimation", "prediction")
SERVICES = ("planning", "recorder") + SHELLS
enc = msgspec.json.encode


class Lab:
    def __init__(self, tmp):
        self.router = LabRouter(tmp / "lab").start()
        self.dir = self.router.dir
        self.state = tmp / "state"
        self.rec_dir = tmp / "recordings"
        self.secret = self.router.secrets["lab_secret"].encode()
        self.procs: dict[str, Proc] = {}
        self.readers: dict[str, Reader] = {}

    def env(self, name: str) -> dict:
        return {"SWINGSAFE_LAB_SECRET": "", "SWINGSAFE_LAB_SECRET_FILE": "", "SWINGSAFE_STATE_DIR": str(self.state),
                "SWINGSAFE_SERVICE_KEY_FILE": str(self.dir / f"service-key-{name}")}

    def start(self, name: str) -> None:
        client = str(self.dir / f"zenoh-lab-client-{name}.json5")
        if name in SHELLS:
            args = [sys.executable, "-m", "tests.security.shell_node", name, client]
        else:
            args = [sys.executable, "-m", "services.cli", "service", name, "--config", "deploy/lab-client.toml",
                    "--set", f"bus.config_file={client}", "--set", f"recorder.dir={self.rec_dir}"]
        self.procs[name] = Proc(args, env=self.env(name), cwd=ROOT)
        self.readers[name] = Reader(self.procs[name])      # its log is read, so a full pipe never blocks it

    def stop(self) -> None:
        for p in self.procs.values():
            p.stop()
        self.router.stop()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    lab = Lab(tmp_path_factory.mktemp("params"))
    try:
        for name in SERVICES:
            lab.start(name)
        yield lab
    finally:
        lab.stop()


def current(session, service: str, timeout_s: float = 60.0) -> dict:
    dec = msgspec.json.Decoder(ParamState)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for rep in session.get(STATE.format(service), timeout=2.0):
            if rep.ok is not None:
                return dec.decode(rep.ok.payload.to_bytes()).values
        time.sleep(0.2)
    raise AssertionError(f"the {service} params queryable never answered")


class Acks:
    """Every acknowledgement on params/* (the answer to each request), by request id."""

    def __init__(self, session):
        self.got: dict[str, dict] = {}
        self.log: list[tuple[str, bool, str]] = []
        dec = msgspec.json.Decoder(ParamState)

        def on_state(smp):
            st = dec.decode(smp.payload.to_bytes())
            if st.ack is not None:
                self.got[st.ack.request_id] = {"ok": st.ack.ok, "reason": st.ack.reason}
                self.log.append((st.ack.request_id, st.ack.ok, st.ack.reason))
        self.sub = session.declare_subscriber("swingsafe/sim0/params/*", on_state)

    def wait(self, ids, timeout=15.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not set(ids) <= set(self.got):
            time.sleep(0.05)
        assert set(ids) <= set(self.got), f"no answer to {sorted(set(ids) - set(self.got))[:5]}"


def test_unauthorised_retargeted_replayed_or_out_of_range_requests_change_nothing(lab):
    router, secret = lab.router, lab.secret
    with router.session("recorder") as obs, router.session("dashboard") as dash, \
            router.session("estimation") as est:
        acks = Acks(obs)
        before = current(obs, "planning")
        assert before[KEY] == 5.0
        now = time.time()
        k_est = (lab.dir / "service-key-estimation").read_text().strip()
        forged = auth.sign_with(ParamSet(request_id="r-est-key", key=KEY, value=9.0, issued_at=now, rig="sim0",
                                         target="planning", sender="estimation", counter=auth.next_counter()),
                                bytes.fromhex(k_est))
        tries = {
            "unsigned": (dash, ParamSet(request_id="r-unsigned", key=KEY, value=9.0, issued_at=now,
                                        rig="sim0", target="planning")),
            "wrong-secret": (dash, auth.make_request(KEY, 9.0, b"not-the-lab-secret")),
            "out-of-range": (dash, auth.make_request(KEY, 99.0, secret)),
            "not-tunable": (dash, auth.make_request("planner.n_samples", 30, secret, target="planning")),
            "stale": (dash, auth.make_request(KEY, 9.0, secret, now=now - 3600)),
            "future": (dash, auth.make_request(KEY, 9.0, secret, now=now + 30)),
            "wrong-type": (dash, auth.make_request(KEY, "nine", secret)),
            "other-rig": (dash, auth.make_request(KEY, 9.0, secret, rig="sim1")),
            "for-estimation": (dash, auth.make_request("ekf.sigma_lidar_m", 0.02, secret)),
            "estimation-key": (dash, forged),
            # a valid signature, but from a user the ACL does not let steer: never delivered
            "acl": (est, auth.make_request(KEY, 9.0, secret)),
        }
        for _name, (sess, req) in tries.items():
            sess.put(SET.format("planning"), enc(req))
        acks.wait([req.request_id for n, (_s, req) in tries.items() if n != "acl"])
        time.sleep(0.5)
        reasons = {n: acks.got.get(req.request_id) for n, (_s, req) in tries.items()}
        assert reasons.pop("acl") is None, "the ACL let a non-dashboard user's request through"
        for name, a in reasons.items():
            assert a["ok"] is False and a["reason"], (name, a)
        assert "unsigned" in reasons["unsigned"]["reason"]
        assert "future" in reasons["future"]["reason"] and "stale" in reasons["stale"]["reason"]
        assert "rig 'sim1'" in reasons["other-rig"]["reason"]
        assert "service 'estimation'" in reasons["for-estimation"]["reason"]
        assert "bad signature" in reasons["estimation-key"]["reason"], "estimation's own key signed for planning"
        assert current(obs, "planning") == before, "a refused request changed a value"

        # positive control; then a replay of the accepted request, before and after a restart
        a = auth.make_request(KEY, 6.0, secret, sender="dashboard@sim0")
        b = auth.make_request(KEY, 7.5, secret, sender="dashboard@sim0")
        for r in (a, b):
            dash.put(SET.format("planning"), enc(r))
            acks.wait([r.request_id])
        assert acks.got[a.request_id]["ok"] and acks.got[b.request_id]["ok"], acks.got
        n = len(acks.log)
        dash.put(SET.format("planning"), enc(a))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(acks.log) == n:
            time.sleep(0.05)
        replay = acks.log[n:]
        assert replay and replay[0][:2] == (a.request_id, False) and "replayed" in replay[0][2], replay
        after = current(obs, "planning")
        assert after[KEY] == 7.5
        assert {k: v for k, v in after.items() if k != KEY} == {k: v for k, v in before.items() if k != KEY}

        lab.procs["planning"].stop()
        lab.start("planning")
        restarted = current(obs, "planning")
        assert restarted[KEY] == 5.0, "a restarted service starts from its configuration"
        n = len(acks.log)
        dash.put(SET.format("planning"), enc(b))        # b was accepted before the restart
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and len(acks.log) == n:
            time.sleep(0.05)
        assert acks.log[n:] and acks.log[n][1] is False and "replayed" in acks.log[n][2], acks.log[n:]
        assert current(obs, "planning")[KEY] == 5.0, "the replay after the restart changed the value"
        acks.sub.undeclare()
    entries = [e for e in audit.read(lab.state / "audit.jsonl") if e.source == "planning" and e.event == "param_set"]
    assert any(e.ok and e.new == 7.5 and e.old == 6.0 and e.key == KEY for e in entries), "the accepted change"
    assert any(not e.ok and "future" in e.reason for e in entries)


def hostile(p) -> list:
    """Well-formed JSON values that pass no sane check for this key."""
    big = 10.0 ** 308
    out = [None, {"x": 1}, "x" * 20000, [[[[[[1]]]]]]]
    if p.kind is bool:
        return out + ["yes", 2, -1, [True]]
    if p.choices is not None:
        return out + ["../../etc/passwd", "", "<script>alert(1)</script>", 1, [p.choices[0]]]
    if p.kind is list:
        return out + [[big] * 3, [-big] * 3, [1.0] * 1000, "[1e999, 0, 0]", ["nan", 0, 0]]
    vals = [big, -big, "1e999", "-1e999", "nan", "inf", 10 ** 40, [p.default]]
    if p.hi is not None:
        vals += [p.hi + max(abs(p.hi), 1.0), float(p.hi) * 1e6]
    if p.lo is not None:
        vals += [p.lo - max(abs(p.lo), 1.0)]
    if p.kind is int:
        vals += [1.5]
    return out + vals


def test_hostile_values_on_every_steering_topic_are_refused_with_a_reason_in_the_audit_log(lab):
    secret = lab.secret
    reg = registry()
    keys = {svc: sorted(k for k, p in reg.items() if p.tunable and p.owner == svc) for svc in SERVICES}
    assert all(keys[s] for s in SERVICES), keys
    with lab.router.session("recorder") as obs, lab.router.session("dashboard") as dash:
        acks = Acks(obs)
        before = {svc: current(obs, svc) for svc in SERVICES}
        sent: dict[str, tuple[str, str, object]] = {}
        for svc in SERVICES:
            # reliable and blocking, as the dashboard publishes: a burst of puts is not dropped on the way
            pub = dash.declare_publisher(SET.format(svc), congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE)
            for key in keys[svc]:
                for v in hostile(reg[key]):
                    req = auth.make_request(key, v, secret, sender="dashboard@sim0")
                    sent[req.request_id] = (svc, key, v)
                    pub.put(enc(req))
            pub.undeclare()
        # recorder/control: well-formed and hostile (a path out of the recordings folder, a bad command)
        ctl = {"escape": {"cmd": "start", "session": "../../../../tmp/escaped", "notes": "x"},
               "cmd": {"cmd": "rm -rf /", "session": "s", "notes": ""}, "not-a-dict": ["start"],
               "wrong-key": None}
        ctl_reqs = {}
        for name, value in ctl.items():
            key = "planner.buffer_deg" if name == "wrong-key" else "recorder.control"
            ctl_reqs[name] = auth.make_request(key, value if value is not None else {"cmd": "start"}, secret,
                                               target="recorder", sender="dashboard@sim0")
        got_state: list[dict] = []
        rs = obs.declare_subscriber("swingsafe/sim0/recorder/state",
                                    lambda smp: got_state.append(msgspec.json.decode(smp.payload.to_bytes())))
        for name, req in ctl_reqs.items():
            dash.put("swingsafe/sim0/recorder/control", enc(req))
            time.sleep(0.3)
        try:
            acks.wait(list(sent), timeout=60)
        except AssertionError:
            lost = [sent[r][:2] for r in sent if r not in acks.got]
            raise AssertionError(f"{len(lost)} of {len(sent)} unanswered, e.g. {lost[:8]}") from None
        time.sleep(1.0)
        rs.undeclare()
        after = {svc: current(obs, svc) for svc in SERVICES}
        acks.sub.undeclare()
    accepted = [(sent[r][1], sent[r][2] if not isinstance(sent[r][2], str) else sent[r][2][:40])
                for r, a in acks.got.items() if r in sent and a["ok"]]
    assert accepted == [], f"hostile values accepted: {accepted}"
    assert after == before, "a hostile value changed something"
    by_id = {e.request_id: e for e in audit.read(lab.state / "audit.jsonl") if e.event == "param_set"}
    missing = [sent[r][1] for r in sent if r not in by_id]
    assert not missing, f"refusals not in the audit log: {missing[:5]}"
    for rid, a in acks.got.items():
        if rid in sent:
            e = by_id[rid]
            assert not e.ok and e.reason == a["reason"] and e.source == sent[rid][0], (e, a)
            assert len(a["reason"]) <= 300, "a refusal echoes a hostile value unbounded"
    # the recorder: the escaping session name is made safe, the rest refused, all audited
    rec = {e.request_id: e for e in audit.read(lab.state / "audit.jsonl") if e.source == "recorder"}
    esc = rec.get(ctl_reqs["escape"].request_id)
    assert esc is not None and esc.ok, esc
    files = [p for p in lab.rec_dir.rglob("*.mcap")]
    assert files and all(lab.rec_dir.resolve() in p.resolve().parents for p in files), files
    assert any("escaped" in p.name for p in files), "the escaping session was recorded, under a safe name"
    for name in ("cmd", "not-a-dict", "wrong-key"):
        e = rec.get(ctl_reqs[name].request_id)
        assert e is not None and not e.ok and e.reason, (name, e)
    assert any(st.get("last_request") == ctl_reqs["cmd"].request_id and not st.get("last_ok") for st in got_state), \
        "the recorder answered the bad command on recorder/state"


def test_the_recorder_keeps_the_audit_trail_with_the_session(lab):
    """audit/{service} is a bus topic the recorder stores: a refused change made during a recording is in it."""
    from services.common.mcap_io import read_messages

    secret = lab.secret
    with lab.router.session("recorder") as obs, lab.router.session("dashboard") as dash:
        acks = Acks(obs)
        for svc in ("recorder", "planning"):       # both are up (they answer their queryables)
            current(obs, svc)
        states: list[dict] = []
        rs = obs.declare_subscriber("swingsafe/sim0/recorder/state",
                                    lambda smp: states.append(msgspec.json.decode(smp.payload.to_bytes())))

        def control(cmd: str, session: str = "") -> dict:
            req = auth.make_request("recorder.control", {"cmd": cmd, "session": session, "notes": ""}, secret,
                                    target="recorder", sender="dashboard@sim0")
            dash.put("swingsafe/sim0/recorder/control", enc(req))
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline:
                done = [s for s in states if s.get("last_request") == req.request_id]
                if done:
                    return done[-1]
                time.sleep(0.05)
            raise AssertionError(f"the recorder never answered {cmd}")

        control("stop")                          # whatever an earlier test left running
        st = control("start", "audited")
        assert st["last_ok"] and st["recording"], st
        time.sleep(0.5)
        bad = auth.make_request(KEY, 1e9, secret, sender="dashboard@sim0")
        dash.put(SET.format("planning"), enc(bad))
        acks.wait([bad.request_id])
        time.sleep(0.5)
        st = control("stop")
        rs.undeclare()
        acks.sub.undeclare()
    path = st["path"]
    got = [(name, m) for _rig, name, m, _t in read_messages(path, topics=["audit/*"])]
    planning = [m for name, m in got if name == "audit/planning"]
    assert any(m.request_id == bad.request_id and not m.ok and m.key == KEY for m in planning), got
    assert any(name == "audit/recorder" and m.event == "record_start" and m.ok for name, m in got), got
