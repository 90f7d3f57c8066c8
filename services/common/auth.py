"""Who may steer: HMAC-signed parameter requests (issue 7, "Who may do what").

viser has no authentication, so the dashboard checks the clinician passcode on
the server and signs each accepted change with the lab secret.  Every service
verifies the signature, the age and the uniqueness of a request before it even
validates the value, so a ``params/*`` message that does not come from an
authorised dashboard session changes nothing, whoever put it on the bus.
"""
from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import time
from collections import OrderedDict

from schemas.messages import ParamSet

SECRET_ENV = "SWINGSAFE_LAB_SECRET"
MAX_AGE_S = 30.0


def lab_secret() -> bytes | None:
    s = os.environ.get(SECRET_ENV, "")
    return s.encode() if s else None


def new_secret() -> str:
    return secrets.token_hex(32)


def _canonical(req: ParamSet) -> bytes:
    return json.dumps([req.request_id, req.key, req.value, round(req.issued_at, 6), req.session],
                      separators=(",", ":"), sort_keys=True, default=str).encode()


def sign(req: ParamSet, secret: bytes) -> ParamSet:
    sig = hmac.new(secret, _canonical(req), hashlib.sha256).hexdigest()
    return ParamSet(request_id=req.request_id, key=req.key, value=req.value,
                    issued_at=req.issued_at, session=req.session, signature=sig)


def make_request(key: str, value, secret: bytes, session: str = "", now: float | None = None) -> ParamSet:
    req = ParamSet(request_id=secrets.token_hex(8), key=key, value=value,
                   issued_at=time.time() if now is None else now, session=session)
    return sign(req, secret)


class RequestVerifier:
    """Signature, freshness and replay checks; returns a reason string or '' when accepted."""

    def __init__(self, secret: bytes | None, max_age_s: float = MAX_AGE_S, memory: int = 4096):
        self.secret = secret
        self.max_age_s = max_age_s
        self._seen: OrderedDict[str, None] = OrderedDict()
        self._memory = memory

    def check(self, req: ParamSet, now: float | None = None) -> str:
        if self.secret is None:
            return "this service has no lab secret: remote parameter changes are disabled"
        if not req.signature:
            return "unsigned request: only an authorised dashboard session may change parameters"
        good = hmac.new(self.secret, _canonical(req), hashlib.sha256).hexdigest()
        if not hmac.compare_digest(good, req.signature):
            return "bad signature: request not from an authorised dashboard session"
        now = time.time() if now is None else now
        if abs(now - req.issued_at) > self.max_age_s:
            return f"stale request ({now - req.issued_at:.0f} s old)"
        if req.request_id in self._seen:
            return "replayed request"
        self._seen[req.request_id] = None
        while len(self._seen) > self._memory:
            self._seen.popitem(last=False)
        return ""
