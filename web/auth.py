"""The clinician role, checked on the server (issue 7, "Who may do what").

viser has no authentication: anyone who reaches the page watches.  Each browser
(viser client id) starts as a *viewer*; it becomes a *clinician* by typing the
passcode.  Every steering callback of the dashboard asks :meth:`Roles.is_clinician`
for the client that sent it, so a hidden or disabled button is never the only guard.
Only changes from a clinician are signed with the lab secret (services verify it).
"""
from __future__ import annotations

import hmac
import secrets
import time
from dataclasses import dataclass


def new_passcode() -> str:
    """A passcode a clinician can type: 4 groups of 4 lowercase letters/digits."""
    alphabet = "abcdefghjkmnpqrstuvwxyz23456789"
    return "-".join("".join(secrets.choice(alphabet) for _ in range(4)) for _ in range(4))


@dataclass
class _Attempts:
    failures: int = 0
    locked_until: float = 0.0


class Roles:
    """Per-client roles with a constant-time passcode check and a lockout after repeated failures."""

    def __init__(self, passcode: str, max_failures: int = 5, lockout_s: float = 30.0, clock=time.monotonic):
        if not passcode:
            raise ValueError("empty passcode")
        self._passcode = passcode.encode()
        self.max_failures = max_failures
        self.lockout_s = lockout_s
        self._clock = clock
        self._clinicians: set[int] = set()
        self._attempts: dict[int, _Attempts] = {}

    def login(self, client_id: int, passcode: str) -> tuple[bool, str]:
        """Check a passcode for one client; returns (ok, message for that client)."""
        a = self._attempts.setdefault(client_id, _Attempts())
        now = self._clock()
        if now < a.locked_until:
            return False, f"locked out for {a.locked_until - now:.0f} s after {self.max_failures} wrong passcodes"
        if hmac.compare_digest(passcode.strip().encode(), self._passcode):
            a.failures = 0
            self._clinicians.add(client_id)
            return True, "clinician"
        a.failures += 1
        if a.failures >= self.max_failures:
            a.failures = 0
            a.locked_until = now + self.lockout_s
            return False, f"wrong passcode; locked out for {self.lockout_s:.0f} s"
        return False, "wrong passcode"

    def logout(self, client_id: int) -> None:
        self._clinicians.discard(client_id)

    def forget(self, client_id: int) -> None:
        """A browser disconnected: its role ends with it."""
        self._clinicians.discard(client_id)
        self._attempts.pop(client_id, None)

    def is_clinician(self, client_id: int | None) -> bool:
        return client_id is not None and client_id in self._clinicians

    @property
    def clinicians(self) -> int:
        return len(self._clinicians)
