"""Clinician accounts, lockout and idle timeout (web/auth.py), and the `users`/`audit` commands."""
from __future__ import annotations

import io
import json
import os
import sys

import pytest

from services.common import audit
from web.auth import AccountError, Accounts, Roles

PW = "correct-horse-battery"


def _roles(state, clock, **kw):
    return Roles("demo-passcode", max_failures=3, lockout_s=60, clock=lambda: clock[0],
                 accounts=Accounts(state), lockout_path=state / "lockout.json", **kw)


def test_accounts_are_salted_scrypt_hashes_in_a_private_file(tmp_path):
    a = Accounts(tmp_path)
    a.add("alice", PW, "clinician")
    a.add("bob", PW, "viewer")
    text = (tmp_path / "users.json").read_text()
    assert PW not in text
    users = json.loads(text)
    assert users["alice"]["salt"] != users["bob"]["salt"] and users["alice"]["hash"] != users["bob"]["hash"]
    assert users["alice"]["n"] >= 2 ** 14, "a slow hash"
    assert oct(os.stat(tmp_path / "users.json").st_mode & 0o777) == "0o600"
    assert a.verify("alice", PW) == "clinician" and a.verify("alice", PW + "x") is None
    assert a.verify("nobody", PW) is None
    for bad in [("Alice!", PW, "viewer"), ("carol", "short", "viewer"), ("dave", PW, "root"),
                ("passcode", PW, "admin"), ("alice", PW, "viewer")]:
        with pytest.raises(AccountError):
            a.add(*bad)


def test_demo_passcode_only_while_no_account_exists(tmp_path):
    clock = [1000.0]
    r = _roles(tmp_path, clock)
    assert r.demo and r.login(1, "demo-passcode")[0] and r.is_clinician(1)
    Accounts(tmp_path).add("alice", PW, "clinician")     # e.g. `swingsafe users add` while running
    assert not r.demo and not r.is_clinician(1), "the passcode session ends once accounts exist"
    assert r.login(2, "demo-passcode") == (False, "wrong account name or password")
    assert r.login(3, PW, name="alice")[0] and r.is_clinician(3) and r.name_of(3) == "alice"


def test_lockout_per_account_and_per_address_survives_reconnect_and_restart(tmp_path):
    clock = [1000.0]
    Accounts(tmp_path).add("alice", PW, "clinician")
    Accounts(tmp_path).add("bob", PW, "clinician")
    r = _roles(tmp_path, clock)
    for cid in (1, 2, 3):          # three browsers (a reconnect is a new client id) from three addresses
        ok, why = r.login(cid, "guess", name="alice", address=f"10.0.0.{cid}")
        assert not ok
    assert "locked out" in why
    r.forget(3)
    ok, why = r.login(4, PW, name="alice", address="10.0.0.9")
    assert not ok and "account alice" in why, "the account is locked, whatever the browser or address"
    # a restart: a new Roles reads lockout.json
    r2 = _roles(tmp_path, clock)
    assert not r2.login(5, PW, name="alice", address="10.0.0.9")[0]
    # per address: one address guessing several accounts is locked for all of them
    for name in ("bob", "carol", "dave"):
        r2.login(6, "guess", name=name, address="10.9.9.9")
    ok, why = r2.login(7, PW, name="bob", address="10.9.9.9")
    assert not ok and "this address" in why
    assert r2.login(8, PW, name="bob", address="10.0.0.8")[0], "bob from elsewhere: bob's count is 1 of 3"
    clock[0] += 61
    r3 = _roles(tmp_path, clock)
    assert r3.login(9, PW, name="alice", address="10.0.0.9")[0], "the lockout ends after lockout_s"


def test_idle_timeout_and_revocation_end_sessions(tmp_path):
    clock = [1000.0]
    acc = Accounts(tmp_path)
    acc.add("alice", PW, "clinician")
    acc.add("root1", PW, "admin")
    r = _roles(tmp_path, clock, idle_timeout_s=300)
    assert r.login(1, PW, name="alice")[0] and r.login(2, PW, name="root1")[0]
    assert r.is_admin(2) and not r.is_admin(1)
    clock[0] += 200
    r.touch(1)                      # a steering action keeps alice's session alive
    clock[0] += 200
    assert r.is_clinician(1) and not r.is_clinician(2), "root1 idle for 400 s > 300 s"
    ended = {cid: why for cid, _s, why in r.expire()}
    assert ended == {2: "idle for more than 300 s"}
    acc.set_role("alice", "viewer")
    assert not r.is_clinician(1), "demoted: at once, before expire() runs"
    assert {cid: why for cid, _s, why in r.expire()} == {1: "role changed to viewer"}
    assert r.login(3, PW, name="alice")[0] and r.role_of(3) == "viewer" and not r.is_clinician(3)
    acc.revoke("alice")
    assert r.role_of(3) == "viewer" and [w for _c, _s, w in r.expire()] == ["account revoked"]


class _Run:
    def __init__(self, rc, out, err):
        self.returncode, self.stdout, self.stderr = rc, out, err


@pytest.fixture
def cli(monkeypatch, capsys):
    """`swingsafe ARGS` in this process (the same main() as the console script; seconds faster)."""
    from services.cli import main

    def run(state, *args, stdin=""):
        monkeypatch.setenv("SWINGSAFE_STATE_DIR", str(state))
        monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
        capsys.readouterr()
        try:
            rc = main(list(args))
        except SystemExit as e:
            rc = e.code
        out, err = capsys.readouterr()
        return _Run(rc, out, err)
    return run


def test_users_and_audit_commands(tmp_path, cli):
    r = cli(tmp_path, "users", "add", "alice", "--role", "clinician", "--password-stdin", stdin=PW + "\n")
    assert r.returncode == 0, r.stderr
    assert cli(tmp_path, "users", "role", "alice", "admin").returncode == 0
    bad = cli(tmp_path, "users", "add", "Bad!", "--role", "viewer", "--generate")
    assert bad.returncode == 2 and "account name" in bad.stderr and "password for" not in bad.stdout
    assert "alice" in cli(tmp_path, "users", "list").stdout and "admin" in cli(tmp_path, "users", "list").stdout
    assert cli(tmp_path, "users", "revoke", "alice").returncode == 0
    assert "no accounts" in cli(tmp_path, "users", "list").stdout
    events = [(e.event, e.ok, e.key) for e in audit.read(tmp_path / "audit.jsonl")]
    assert events == [("user_add", True, "alice"), ("role_change", True, "alice"), ("user_add", False, "Bad!"),
                      ("user_revoke", True, "alice")]
    out = cli(tmp_path, "audit", "--refused").stdout.strip().splitlines()
    assert len(out) == 1 and "REFUSED" in out[0] and "Bad!" in out[0]
    js = [json.loads(x) for x in cli(tmp_path, "audit", "--json", "--event", "role_change").stdout.splitlines()]
    assert [(e["old"], e["new"]) for e in js] == [("clinician", "admin")]
    assert len(cli(tmp_path, "audit", "--last", "2").stdout.strip().splitlines()) == 2
