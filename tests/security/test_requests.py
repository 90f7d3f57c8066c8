"""Signed requests bound to their target (services/common/auth.py): unit checks of every refusal.

The live counterparts (a real router and a real service process, restarted) are in
tests/lab/test_params_security.py.
"""
from __future__ import annotations

import json
import time

import msgspec
import pytest

from schemas.messages import ParamSet
from services.common import auth

SECRET = b"lab-secret-for-tests-0123456789"
KEY = "planner.buffer_deg"


def _verifier(tmp_path, service="planning", rig="sim0", key=None):
    store = auth.CounterStore(tmp_path / "auth" / f"counters-{rig}-{service}.json")
    return auth.RequestVerifier(None, service=service, rig=rig, key=key or auth.service_key(SECRET, service),
                                store=store)


def test_a_request_is_accepted_once_and_its_counter_kept_on_disk(tmp_path):
    v = _verifier(tmp_path)
    req = auth.make_request(KEY, 6.0, SECRET, rig="sim0", sender="dash", counter=10)
    assert v.check(req) == ""
    assert "replayed" in v.check(req), "the same request twice"
    older = auth.make_request(KEY, 7.0, SECRET, rig="sim0", sender="dash", counter=9)
    assert "replayed" in v.check(older), "a lower counter of the same sender (an older capture)"
    assert json.loads((tmp_path / "auth" / "counters-sim0-planning.json").read_text()) == {"dash": 10}
    # a restarted service (a new verifier on the same file) still refuses it
    v2 = _verifier(tmp_path)
    assert "replayed" in v2.check(req)
    assert v2.check(auth.make_request(KEY, 6.0, SECRET, rig="sim0", sender="dash", counter=11)) == ""
    # counters are per sender: another sender starts its own sequence
    assert v2.check(auth.make_request(KEY, 6.0, SECRET, rig="sim0", sender="other", counter=1)) == ""


def test_retargeted_requests_are_refused(tmp_path):
    v = _verifier(tmp_path)
    other_rig = auth.make_request(KEY, 6.0, SECRET, rig="sim1")
    assert "rig 'sim1'" in v.check(other_rig)
    # the same request with its rig field edited back: the signature no longer matches
    edited = msgspec.structs.replace(other_rig, rig="sim0")
    assert "bad signature" in v.check(edited)
    for_estimation = auth.make_request("ekf.sigma_lidar_m", 0.02, SECRET, rig="sim0")
    assert for_estimation.target == "estimation"
    assert "service 'estimation'" in v.check(for_estimation)
    assert "bad signature" in v.check(msgspec.structs.replace(for_estimation, target="planning"))


def test_one_services_key_cannot_sign_for_another(tmp_path):
    """A service holds only its own HKDF-derived key: with it, requests for another service fail."""
    k_est = auth.service_key(SECRET, "estimation")
    k_plan = auth.service_key(SECRET, "planning")
    assert k_est != k_plan and len(k_plan) == 32 and SECRET not in (k_est, k_plan)
    forged = auth.sign_with(ParamSet(request_id="f1", key=KEY, value=9.0, issued_at=time.time(), rig="sim0",
                                     target="planning", sender="estimation", counter=1), k_est)
    assert "bad signature" in _verifier(tmp_path).check(forged)
    # the same fields signed with planning's key pass: the key, not the fields, made the difference
    good = auth.sign_with(msgspec.structs.replace(forged, signature=""), k_plan)
    assert _verifier(tmp_path).check(good) == ""
    # RFC 5869 test case 1 (A.1): the HKDF is the standard one
    okm = auth.hkdf(bytes.fromhex("0b" * 22), bytes.fromhex("f0f1f2f3f4f5f6f7f8f9"),
                    salt=bytes.fromhex("000102030405060708090a0b0c"), length=42)
    assert okm.hex() == ("3cb25f25faacd57a90434f64d0362f2a2d2d0a90cf1a5a4c5db02d56ecc4c5bf"
                         "34007208d5b887185865")


def test_future_dated_and_stale_requests_are_refused(tmp_path):
    v = _verifier(tmp_path)
    now = time.time()
    assert "future" in v.check(auth.make_request(KEY, 6.0, SECRET, now=now + 10))
    assert "stale" in v.check(auth.make_request(KEY, 6.0, SECRET, now=now - 60))
    assert v.check(auth.make_request(KEY, 6.0, SECRET, now=now + 1.0)) == "", "within the allowed clock skew"


def test_unsigned_wrong_secret_and_no_key(tmp_path):
    v = _verifier(tmp_path)
    assert "unsigned" in v.check(ParamSet(request_id="u", key=KEY, value=1.0, issued_at=time.time(),
                                          rig="sim0", target="planning"))
    assert "bad signature" in v.check(auth.make_request(KEY, 6.0, b"not-the-lab-secret"))
    none = auth.RequestVerifier(None, service="planning", rig="sim0")
    assert "no lab secret" in none.check(auth.make_request(KEY, 6.0, SECRET))


def test_a_damaged_counter_file_refuses_everything_without_stopping(tmp_path):
    p = tmp_path / "auth" / "counters-sim0-planning.json"
    p.parent.mkdir(parents=True)
    p.write_text("{not json")
    v = _verifier(tmp_path)
    why = v.check(auth.make_request(KEY, 6.0, SECRET))
    assert "unreadable" in why, why


def test_a_refused_request_does_not_consume_the_counter(tmp_path):
    v = _verifier(tmp_path)
    bad = auth.make_request(KEY, 6.0, SECRET, rig="sim0", sender="dash", counter=50, now=time.time() + 60)
    assert "future" in v.check(bad)
    assert v.check(auth.make_request(KEY, 6.0, SECRET, rig="sim0", sender="dash", counter=20)) == ""


def test_the_dashboard_signers_counter_survives_its_restart(tmp_path, monkeypatch):
    path = tmp_path / "sender.counter"
    s1 = auth.Signer(SECRET, "dashboard@sim0", path)
    a = s1.request(KEY, 6.0, "sim0", session="alice#1")
    # a clock that went back an hour: the restarted dashboard still counts above its last request
    real = time.time_ns
    monkeypatch.setattr(auth.time, "time_ns", lambda: real() - 3600 * 10 ** 9)
    s2 = auth.Signer(SECRET, "dashboard@sim0", path)
    b = s2.request(KEY, 7.0, "sim0", session="alice#2")
    assert b.counter > a.counter and b.sender == a.sender == "dashboard@sim0"
    v = _verifier(tmp_path)
    assert v.check(a) == "" and v.check(b) == ""
    assert a.target == "planning" and a.rig == "sim0" and a.session == "alice#1"


@pytest.mark.parametrize("field,value", [("value", 7.5), ("key", "planner.other"), ("session", "mallory#9"),
                                         ("sender", "other"), ("counter", 10 ** 15), ("issued_at", 1.0)])
def test_every_signed_field_is_covered(tmp_path, field, value):
    req = auth.make_request(KEY, 6.0, SECRET)
    assert "bad signature" in _verifier(tmp_path).check(msgspec.structs.replace(req, **{field: value}))
