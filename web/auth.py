"""Who may steer, checked on the server: clinician accounts, lockout, idle timeout (issues 7 and 16).

viser has no authentication: anyone who reaches the page watches.  Each browser (viser client
id) starts as a *viewer*.  It gets a role by logging in:

* **accounts** (``swingsafe users add NAME --role viewer|clinician|admin``, :class:`Accounts`):
  a name and a password, checked against a salted scrypt hash in the lab's state folder
  (``users.json``, 0600).  A clinician steers; an admin also lists and revokes accounts;
* **the demo passcode** (no account exists yet): the single passcode printed by ``swingsafe up``
  gives the clinician role.  It is the zero-set-up default of ``make demo``, and the page says so.
  Once one account exists the passcode no longer logs anybody in.

Every steering callback asks :meth:`Roles.is_clinician` for the client that sent it, so a hidden
button is never the only guard; only changes from a clinician are signed.  Failed logins are
counted per account *and* per source address in ``lockout.json`` (wall-clock deadlines): a
reconnect, another browser or a dashboard restart does not reset them.  A session idles out after
``dashboard.idle_timeout_s`` without a steering action or login, and ends when its account is
revoked or loses its role (``users.json`` is re-read when it changes).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from services.common.auth import write_atomic

ROLES = ("viewer", "clinician", "admin")
RANK = {r: i for i, r in enumerate(ROLES)}
NAME_RE = re.compile(r"^[a-z0-9][a-z0-9._-]{0,31}$")
PASSCODE_ACCOUNT = "passcode"            # who the audit log names in demo mode
MIN_PASSWORD = 10
# scrypt cost: 16 MiB and ~50 ms per check; slow for a guesser with a copy of users.json
SCRYPT = {"n": 2 ** 14, "r": 8, "p": 1}


def new_passcode() -> str:
    """A passcode a clinician can type: 4 groups of 4 lowercase letters/digits."""
    alphabet = "abcdefghjkmnpqrstuvwxyz23456789"
    return "-".join("".join(secrets.choice(alphabet) for _ in range(4)) for _ in range(4))


def _hash(password: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return hashlib.scrypt(password.encode(), salt=salt, n=n, r=r, p=p, maxmem=64 * 1024 * 1024, dklen=32)


class AccountError(ValueError):
    pass


class Accounts:
    """``users.json`` in the state folder: name → role and salted scrypt hash. Re-read on change."""

    def __init__(self, folder: str | os.PathLike):
        self.path = Path(folder) / "users.json"
        self._lock = threading.Lock()
        self._mtime = None
        self._users: dict[str, dict] = {}
        self._dummy = {"salt": secrets.token_hex(16), "hash": "00" * 32, **SCRYPT}

    def _load(self) -> dict[str, dict]:
        try:
            m = self.path.stat().st_mtime_ns
        except FileNotFoundError:
            self._users, self._mtime = {}, None
            return self._users
        if m != self._mtime:
            self._users = json.loads(self.path.read_text() or "{}")
            self._mtime = m
        return self._users

    def _save(self, users: dict) -> None:
        write_atomic(self.path, json.dumps(users, indent=1, sort_keys=True))
        self._mtime = None

    def any(self) -> bool:
        with self._lock:
            return bool(self._load())

    def list(self) -> list[tuple[str, str, float]]:
        with self._lock:
            return [(n, u["role"], u.get("created", 0.0)) for n, u in sorted(self._load().items())]

    def role(self, name: str) -> str | None:
        with self._lock:
            u = self._load().get(name)
            return u["role"] if u else None

    def add(self, name: str, password: str, role: str) -> None:
        if not NAME_RE.match(name or ""):
            raise AccountError(f"account name {name!r}: 1-32 of a-z 0-9 . _ - (starting with a letter or digit)")
        if name == PASSCODE_ACCOUNT:
            raise AccountError(f"{name!r} is reserved for the demo passcode")
        if role not in RANK:
            raise AccountError(f"role {role!r}: one of {', '.join(ROLES)}")
        if len(password) < MIN_PASSWORD:
            raise AccountError(f"password too short: at least {MIN_PASSWORD} characters")
        salt = secrets.token_bytes(16)
        with self._lock:
            users = dict(self._load())
            if name in users:
                raise AccountError(f"account {name!r} exists (revoke it first, or use `users role`)")
            users[name] = {"role": role, "salt": salt.hex(), "hash": _hash(password, salt, **SCRYPT).hex(),
                           **SCRYPT, "created": time.time()}
            self._save(users)

    def set_role(self, name: str, role: str) -> str:
        if role not in RANK:
            raise AccountError(f"role {role!r}: one of {', '.join(ROLES)}")
        with self._lock:
            users = dict(self._load())
            if name not in users:
                raise AccountError(f"no account {name!r}")
            old = users[name]["role"]
            users[name] = {**users[name], "role": role}
            self._save(users)
            return old

    def revoke(self, name: str) -> str:
        with self._lock:
            users = dict(self._load())
            if name not in users:
                raise AccountError(f"no account {name!r}")
            old = users.pop(name)["role"]
            self._save(users)
            return old

    def verify(self, name: str, password: str) -> str | None:
        """The account's role if the password is right; None otherwise (as slow for unknown names)."""
        with self._lock:
            u = self._load().get(name)
        rec = u or self._dummy
        good = _hash(password, bytes.fromhex(rec["salt"]), rec["n"], rec["r"], rec["p"])
        return u["role"] if hmac.compare_digest(good, bytes.fromhex(rec["hash"])) and u else None


class Lockout:
    """Failed logins per key (``account:NAME``, ``addr:IP``), kept in ``lockout.json`` (or in memory)."""

    def __init__(self, path: Path | None, max_failures: int, lockout_s: float, clock=time.time):
        self.path = path
        self.max_failures = max_failures
        self.lockout_s = lockout_s
        self.clock = clock
        self._lock = threading.Lock()
        self._d: dict[str, dict] = {}
        if path is not None and path.exists():
            try:
                self._d = json.loads(path.read_text() or "{}")
            except (OSError, ValueError):
                self._d = {}

    def _save(self) -> None:
        if self.path is not None:
            write_atomic(self.path, json.dumps(self._d, sort_keys=True))

    def locked(self, keys: list[str]) -> tuple[str, float]:
        """(key, seconds left) of the first locked key, or ("", 0)."""
        now = self.clock()
        with self._lock:
            for k in keys:
                left = self._d.get(k, {}).get("until", 0.0) - now
                if left > 0:
                    return k, left
        return "", 0.0

    def failure(self, keys: list[str]) -> list[str]:
        """Count one failure on each key; returns the keys that this failure locked."""
        now = self.clock()
        newly = []
        with self._lock:
            for k in keys:
                a = self._d.setdefault(k, {"failures": 0, "until": 0.0})
                a["failures"] += 1
                if a["failures"] >= self.max_failures:
                    a["failures"], a["until"] = 0, now + self.lockout_s
                    newly.append(k)
            self._save()
        return newly

    def success(self, key: str) -> None:
        with self._lock:
            if self._d.pop(key, None) is not None:
                self._save()


@dataclass
class Session:
    name: str
    role: str
    address: str
    last_active: float


class Roles:
    """Per-client roles: accounts (or the demo passcode), lockout, idle timeout, revocation."""

    def __init__(self, passcode: str, max_failures: int = 5, lockout_s: float = 30.0, clock=time.time, *,
                 accounts: Accounts | None = None, lockout_path: Path | None = None,
                 idle_timeout_s: float = 0.0):
        if not passcode and accounts is None:
            raise ValueError("empty passcode")
        self._passcode = passcode.encode()
        self.accounts = accounts
        self.max_failures = max_failures
        self.lockout_s = lockout_s
        self.idle_timeout_s = idle_timeout_s
        self._clock = clock
        self.lockout = Lockout(lockout_path, max_failures, lockout_s, clock)
        self.sessions: dict[int, Session] = {}

    @property
    def demo(self) -> bool:
        """No account exists: the single passcode logs in (make demo's zero set-up)."""
        return self.accounts is None or not self.accounts.any()

    def login(self, client_id: int, secret: str, name: str = "", address: str = "") -> tuple[bool, str]:
        """Check one login attempt; returns (ok, message for that client). The role is in ``sessions``."""
        demo = self.demo
        name = PASSCODE_ACCOUNT if demo else (name or "").strip().lower()
        keys = [f"account:{name}"] + ([f"addr:{address}"] if address else [])
        key, left = self.lockout.locked(keys)
        what = "passcode" if demo else "password"
        if left > 0:
            who = "this address" if key.startswith("addr:") else ("the passcode" if demo else f"account {name}")
            return False, f"locked out for {left:.0f} s after {self.max_failures} wrong {what}s ({who})"
        if demo:
            role = "clinician" if self._passcode and hmac.compare_digest((secret or "").strip().encode(),
                                                                         self._passcode) else None
        else:
            role = self.accounts.verify(name, secret or "")
        if role is None:
            newly = self.lockout.failure(keys)
            if newly:
                return False, f"wrong {what}; locked out for {self.lockout_s:.0f} s"
            return False, f"wrong {what}" if demo else "wrong account name or password"
        self.lockout.success(f"account:{name}")
        self.sessions[client_id] = Session(name, role, address, self._clock())
        return True, role

    def logout(self, client_id: int) -> Session | None:
        return self.sessions.pop(client_id, None)

    def forget(self, client_id: int) -> None:
        """A browser disconnected: its session ends with it (its failed attempts are kept)."""
        self.sessions.pop(client_id, None)

    def touch(self, client_id: int | None) -> None:
        s = self.sessions.get(client_id) if client_id is not None else None
        if s is not None:
            s.last_active = self._clock()

    def expire(self) -> list[tuple[int, Session, str]]:
        """End idle sessions and those whose account was revoked or demoted: (client, session, why)."""
        now = self._clock()
        out = []
        demo = self.demo
        for cid, s in list(self.sessions.items()):
            why = ""
            if self.idle_timeout_s > 0 and now - s.last_active > self.idle_timeout_s:
                why = f"idle for more than {self.idle_timeout_s:.0f} s"
            elif s.name == PASSCODE_ACCOUNT and not demo:
                why = "the demo passcode is off now that accounts exist"
            elif s.name != PASSCODE_ACCOUNT:
                role = self.accounts.role(s.name) if self.accounts is not None else None
                if role is None:
                    why = "account revoked"
                elif role != s.role:
                    why = f"role changed to {role}"
            if why:
                del self.sessions[cid]
                out.append((cid, s, why))
        return out

    def role_of(self, client_id: int | None) -> str:
        s = self.sessions.get(client_id) if client_id is not None else None
        if s is None:
            return "viewer"
        if self.idle_timeout_s > 0 and self._clock() - s.last_active > self.idle_timeout_s:
            return "viewer"          # expire() will end it and say so; until then it steers nothing
        if self.accounts is not None:   # revoked or demoted since login: no longer (users.json is stat'ed)
            if s.name == PASSCODE_ACCOUNT:
                return s.role if self.demo else "viewer"
            if self.accounts.role(s.name) != s.role:
                return "viewer"
        return s.role

    def name_of(self, client_id: int | None) -> str:
        s = self.sessions.get(client_id) if client_id is not None else None
        return s.name if s is not None else ""

    def is_clinician(self, client_id: int | None) -> bool:
        return RANK[self.role_of(client_id)] >= RANK["clinician"]

    def is_admin(self, client_id: int | None) -> bool:
        return self.role_of(client_id) == "admin"

    @property
    def clinicians(self) -> int:
        return sum(1 for s in self.sessions.values() if RANK[s.role] >= RANK["clinician"])
