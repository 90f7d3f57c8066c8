"""Who may steer: signed requests bound to their target (issue 7, hardened in issue 16).

viser has no authentication, so the dashboard checks the clinician's account on the server
and signs each accepted change.  Every service verifies a request before it even validates
the value, so a ``params/*/set`` or ``recorder/control`` message that does not come from an
authorised dashboard session changes nothing, whoever put it on the bus.

A request (:class:`schemas.messages.ParamSet`) is signed with HMAC-SHA256 over
``[v2, rig, target, sender, counter, request_id, key, value, issued_at, session]``:

* **bound to its target.** ``rig`` and ``target`` (the service that owns the key) are signed,
  and the key that signs is the *target's own*: ``HKDF(lab secret, info = "service:" + target)``.
  A service holds only its own derived key (``SWINGSAFE_SERVICE_KEY_FILE``), so a captured or
  stolen key cannot sign for another service, and a request re-addressed to another rig or
  service fails its signature;
* **fresh.** Older than :data:`MAX_AGE_S` or dated more than :data:`MAX_SKEW_S` ahead: refused;
* **once.** ``counter`` grows per ``sender``; the verifier keeps the highest accepted counter per
  sender in a file (written and fsynced *before* the change is applied), so a replay is refused
  even after the service restarts.

The dashboard holds the lab secret (it signs for every service); the services never need it.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import threading
import time
from pathlib import Path

from schemas.messages import ParamSet

SECRET_ENV = "SWINGSAFE_LAB_SECRET"
SECRET_FILE_ENV = "SWINGSAFE_LAB_SECRET_FILE"
SERVICE_KEY_ENV = "SWINGSAFE_SERVICE_KEY"            # hex, this process's service key only
SERVICE_KEY_FILE_ENV = "SWINGSAFE_SERVICE_KEY_FILE"
STATE_ENV = "SWINGSAFE_STATE_DIR"
DEFAULT_STATE_DIR = "recordings/.lab"                 # = lab.state_dir's default
MAX_AGE_S = 30.0
MAX_SKEW_S = 2.0          # clocks of the lab's machines agree this well (NTP); more ahead is refused
VERSION = "swingsafe-req-v2"
CONTROL_KEY = "recorder.control"


# ---------------------------------------------------------------------- secrets and keys
def _read(path: str) -> str:
    with open(path) as f:
        return f.read().strip()


def lab_secret() -> bytes | None:
    s = os.environ.get(SECRET_ENV, "")
    if not s and os.environ.get(SECRET_FILE_ENV):
        try:
            s = _read(os.environ[SECRET_FILE_ENV])
        except OSError:
            s = ""
    return s.encode() if s else None


def new_secret() -> str:
    return secrets.token_hex(32)


def hkdf(ikm: bytes, info: bytes, salt: bytes = b"swingsafe/v2", length: int = 32) -> bytes:
    """HKDF-SHA256 (RFC 5869), extract then expand."""
    prk = hmac.new(salt, ikm, hashlib.sha256).digest()
    out, block, i = b"", b"", 1
    while len(out) < length:
        block = hmac.new(prk, block + info + bytes([i]), hashlib.sha256).digest()
        out += block
        i += 1
    return out[:length]


def service_key(secret: bytes, service: str) -> bytes:
    """The key that signs and verifies requests for one service, derived from the lab secret."""
    return hkdf(secret, b"service:" + service.encode())


def own_service_key(service: str) -> bytes | None:
    """This process's key for ``service``: its own key file/variable, else derived from the lab secret."""
    hexkey = os.environ.get(SERVICE_KEY_ENV, "")
    if not hexkey and os.environ.get(SERVICE_KEY_FILE_ENV):
        try:
            hexkey = _read(os.environ[SERVICE_KEY_FILE_ENV])
        except OSError:
            hexkey = ""
    if hexkey:
        try:
            return bytes.fromhex(hexkey)
        except ValueError:
            return None
    s = lab_secret()
    return service_key(s, service) if s else None


def state_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The lab's state folder: accounts, lockouts, audit log, request counters."""
    return Path(explicit or os.environ.get(STATE_ENV) or DEFAULT_STATE_DIR)


def target_of(key: str) -> str:
    """The service a key belongs to (the owner in the registry; the recorder for recorder.control)."""
    if key == CONTROL_KEY:
        return "recorder"
    from services.common.config import registry

    p = registry().get(key)
    return p.owner if p is not None else key.split(".", 1)[0]


# ---------------------------------------------------------------------- durable state
def write_atomic(path: Path, text: str, mode: int = 0o600) -> None:
    """Replace ``path`` with ``text``: temp file, fsync, rename, fsync of the folder (crash-safe)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class CounterStore:
    """Highest accepted counter per sender; on disk when ``path`` is given (else this process only)."""

    def __init__(self, path: Path | None = None, keep: int = 10000):
        self.path = path
        self.keep = keep
        self._lock = threading.Lock()
        self._hi: dict[str, int] = {}
        self.error = ""
        if path is not None and path.exists():
            try:
                self._hi = {str(k): int(v) for k, v in json.loads(path.read_text()).items()}
            except (OSError, ValueError, AttributeError):
                # a damaged file must not open the door to replays, nor stop the service (a planner
                # that stops is worse): every request is refused, with this reason, until it is fixed
                self.error = f"{path}: request counter file unreadable; fix or delete it"

    def highest(self, sender: str) -> int:
        return self._hi.get(sender, -1)

    def advance(self, sender: str, counter: int) -> bool:
        """Record ``counter`` for ``sender`` if it is higher than any before (durably); else False."""
        with self._lock:
            if self.error or counter <= self._hi.get(sender, -1):
                return False
            self._hi[sender] = counter
            if len(self._hi) > self.keep:        # the oldest (lowest counters) go first
                for s, _ in sorted(self._hi.items(), key=lambda kv: kv[1])[: len(self._hi) - self.keep]:
                    del self._hi[s]
            if self.path is not None:
                write_atomic(self.path, json.dumps(self._hi, sort_keys=True))
            return True


# ---------------------------------------------------------------------- signing
def _canonical(req: ParamSet) -> bytes:
    return json.dumps([VERSION, req.rig, req.target, req.sender, int(req.counter), req.request_id, req.key,
                       req.value, round(req.issued_at, 6), req.session],
                      separators=(",", ":"), sort_keys=True, default=str).encode()


def _mac(key: bytes, req: ParamSet) -> str:
    return hmac.new(key, _canonical(req), hashlib.sha256).hexdigest()


_counter_lock = threading.Lock()
_last_counter = 0


def next_counter() -> int:
    """Microseconds of wall time, strictly increasing in this process: a new process continues above."""
    global _last_counter
    with _counter_lock:
        _last_counter = max(_last_counter + 1, time.time_ns() // 1000)
        return _last_counter


def make_request(key: str, value, secret: bytes, session: str = "", now: float | None = None, *,
                 rig: str = "sim0", target: str | None = None, sender: str = "tool",
                 counter: int | None = None) -> ParamSet:
    """A request signed with the target's key, derived from the lab ``secret``."""
    target = target or target_of(key)
    req = ParamSet(request_id=secrets.token_hex(8), key=key, value=value,
                   issued_at=time.time() if now is None else now, session=session, rig=rig, target=target,
                   sender=sender, counter=next_counter() if counter is None else counter)
    return sign_with(req, service_key(secret, target))


def sign_with(req: ParamSet, key: bytes) -> ParamSet:
    """``req`` signed with one service's key (what a holder of only that key can produce)."""
    import msgspec

    return msgspec.structs.replace(req, signature=_mac(key, req))


class Signer:
    """The dashboard's signer: one sender name, a counter that survives restarts (``counter_path``)."""

    def __init__(self, secret: bytes, sender: str, counter_path: Path | None = None):
        self.secret = secret
        self.sender = sender
        self.counter_path = counter_path
        self._lock = threading.Lock()
        self._last = 0
        if counter_path is not None and counter_path.exists():
            try:
                self._last = int(counter_path.read_text().strip() or 0)
            except (OSError, ValueError):
                self._last = 0

    def _next(self) -> int:
        with self._lock:
            self._last = max(self._last + 1, time.time_ns() // 1000)
            if self.counter_path is not None:
                write_atomic(self.counter_path, str(self._last))
            return self._last

    def request(self, key: str, value, rig: str, session: str = "", target: str | None = None) -> ParamSet:
        return make_request(key, value, self.secret, session, rig=rig, target=target, sender=self.sender,
                            counter=self._next())


# ---------------------------------------------------------------------- verifying
class RequestVerifier:
    """Target, signature, freshness and counter checks; returns a reason string or '' when accepted.

    Bound to one service and rig (:meth:`bind`; the node runtime does it), it verifies with that
    service's key only.  Unbound and holding the lab secret, it verifies any request for its own
    target (a tool that holds the lab secret may do anything anyway).
    """

    def __init__(self, secret: bytes | None, max_age_s: float = MAX_AGE_S, memory: int = 4096, *,
                 service: str | None = None, rig: str | None = None, key: bytes | None = None,
                 store: CounterStore | None = None, max_skew_s: float = MAX_SKEW_S):
        self.secret = secret             # the lab secret (derive per target), or None
        self.key = key                   # this service's own key
        self.max_age_s = max_age_s
        self.max_skew_s = max_skew_s
        self.service = service
        self.rig = rig
        self.store = store or CounterStore(None, keep=memory)

    @classmethod
    def for_service(cls, service: str, rig: str, state: str | os.PathLike | None = None) -> "RequestVerifier":
        """The verifier of a running service: its own key, its counters in the lab's state folder."""
        path = state_dir(state) / "auth" / f"counters-{rig}-{service}.json"
        return cls(None, service=service, rig=rig, key=own_service_key(service), store=CounterStore(path))

    def bind(self, service: str, rig: str) -> "RequestVerifier":
        if self.service is None:
            self.service = service
        if self.rig is None:
            self.rig = rig
        return self

    def _key_for(self, target: str) -> bytes | None:
        if self.key is not None:
            return self.key
        return service_key(self.secret, target) if self.secret is not None else None

    def check(self, req: ParamSet, now: float | None = None) -> str:
        if self.key is None and self.secret is None:
            return "this service has no lab secret: remote parameter changes are disabled"
        if not req.signature:
            return "unsigned request: only an authorised dashboard session may change parameters"
        if self.service is not None and req.target != self.service:
            return f"request for service {req.target!r}, not {self.service!r} (re-targeted?)"
        if self.rig is not None and req.rig != self.rig:
            return f"request for rig {req.rig!r}, not {self.rig!r} (re-targeted?)"
        key = self._key_for(req.target)
        if key is None or not hmac.compare_digest(_mac(key, req), req.signature):
            return "bad signature: request not from an authorised dashboard session"
        now = time.time() if now is None else now
        if req.issued_at - now > self.max_skew_s:
            return f"request dated {req.issued_at - now:.1f} s in the future (allowed skew {self.max_skew_s:.0f} s)"
        if now - req.issued_at > self.max_age_s:
            return f"stale request ({now - req.issued_at:.0f} s old)"
        try:
            fresh = self.store.advance(req.sender, int(req.counter))
        except OSError as e:
            return f"cannot record the request counter ({e.strerror}): refused"
        if not fresh and self.store.error:
            return f"refused: {self.store.error}"
        if not fresh:
            return (f"replayed request: counter {req.counter} of sender {req.sender!r} is not above "
                    f"{self.store.highest(req.sender)}")
        return ""
