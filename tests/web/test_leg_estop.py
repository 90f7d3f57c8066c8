"""The dashboard's leg emergency stop: clinician only, sent as the signed osl.estop request, audited."""
from __future__ import annotations

from web.controls import Controls


class FakeRoles:
    def __init__(self, clinicians):
        self.clinicians = set(clinicians)

    def is_clinician(self, cid):
        return cid in self.clinicians

    def touch(self, cid):
        pass

    def name_of(self, cid):
        return f"user{cid}"

    def role_of(self, cid):
        return "clinician" if cid in self.clinicians else "viewer"


class FakeAudit:
    def __init__(self):
        self.entries = []

    def record(self, event, **kw):
        self.entries.append((event, kw))


class FakeTuning:
    def __init__(self):
        self.requests = []

    def request(self, cid, key, value):
        self.requests.append((cid, key, value))
        return "sent"


class Msg:
    content = ""


class FakeNode:
    def __init__(self):
        self.roles, self.audit, self.tuning = FakeRoles({2}), FakeAudit(), FakeTuning()
        self.secret = b"k"
        self.addresses = {1: "10.0.0.5", 2: "10.0.0.6"}


def test_estop_needs_the_clinician_role_and_is_audited():
    n = FakeNode()
    c = Controls(n)
    c.clients = {1: {"estop_msg": Msg()}, 2: {"estop_msg": Msg()}}
    c.handle("estop", 1, True)                      # a viewer
    assert n.tuning.requests == []
    assert n.audit.entries[-1][0] == "estop" and n.audit.entries[-1][1]["ok"] is False
    assert "clinician" in c.clients[1]["estop_msg"].content
    c.handle("estop", 2, True)                      # a clinician: the signed parameter request
    assert n.tuning.requests == [(2, "osl.estop", True)]
    ev, kw = n.audit.entries[-1]
    assert ev == "estop" and kw["ok"] and kw["actor"] == "user2" and kw["role"] == "clinician" and kw["key"] == "osl.estop"
    c.handle("estop", 2, False)
    assert n.tuning.requests[-1] == (2, "osl.estop", False) and n.audit.entries[-1][0] == "estop_release"
    n.secret = None
    c.handle("estop", 2, True)
    assert len(n.tuning.requests) == 2 and n.audit.entries[-1][1]["ok"] is False
