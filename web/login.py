"""The Clinician folder of each browser: log in and out, the audit trail, account admin (issue 16).

With accounts (``swingsafe users add``) the folder asks for an account name and a password; with
none, for the demo passcode, and says that it is the demo's single shared passcode.  The typed
secret goes to the server (:class:`web.auth.Roles` checks it), the field is cleared after every
attempt and obscured while typed.  Clinicians see the newest audit entries; admins also see the
accounts and may revoke one.  Every login, failure, lockout, logout, idle timeout and revocation
is audited with the account and the browser's source address.

GUI callbacks run on viser's threads and only queue; :meth:`Login.handle` runs on the node's.
"""
from __future__ import annotations

import html
from collections import deque
from datetime import datetime, timezone

from web.auth import PASSCODE_ACCOUNT, RANK, AccountError
from web.render import masked_field_css

DEMO_NOTE = ("_Demo mode: one shared passcode (printed by `swingsafe up`), no named accounts. "
             "Add accounts with `swingsafe users add NAME --role clinician`; the passcode then stops working._")
SHOWN = 8          # audit entries shown to clinicians


def _esc(x) -> str:
    return html.escape(str(x), quote=False)


class Login:
    def __init__(self, roles, audit, inbox):
        self.roles = roles
        self.audit = audit               # services.common.audit.AuditLog of the dashboard
        self.inbox = inbox
        self.recent: deque = deque(maxlen=50)
        self._recent_v = 0
        self._shown: dict[int, tuple] = {}

    # ------------------------------------------------------------------ per browser
    def build(self, gui, cid: int) -> dict:
        w = {}
        with gui.add_folder("Clinician", order=1, expand_by_default=True):
            w["role"] = gui.add_markdown("role: **viewer** (watch only)")
            w["demo"] = gui.add_markdown(DEMO_NOTE)
            w["code"] = gui.add_text("passcode", "", hint="the demo passcode (printed by `swingsafe up`)")
            gui.add_html(masked_field_css(w["code"]))
            w["unlock"] = gui.add_button("Unlock clinician role")
            w["name"] = gui.add_text("account", "", hint="your account (`swingsafe users list`)")
            w["password"] = gui.add_text("password", "", hint="your password; checked on the server")
            gui.add_html(masked_field_css(w["password"]))
            w["login"] = gui.add_button("Log in")
            w["lock"] = gui.add_button("Lock", visible=False)
            w["audit"] = gui.add_markdown("", visible=False)
            w["accounts"] = gui.add_markdown("", visible=False)
            w["revoke_name"] = gui.add_text("revoke account", "", visible=False, hint="admin only")
            w["revoke"] = gui.add_button("Revoke account", visible=False, color="red")
        q = self.inbox.put
        w["unlock"].on_click(lambda e: q(("login", cid, ("", w["code"].value))))
        w["login"].on_click(lambda e: q(("login", cid, (w["name"].value, w["password"].value))))
        w["lock"].on_click(lambda e: q(("logout", cid, None)))
        w["revoke"].on_click(lambda e: q(("revoke", cid, w["revoke_name"].value)))
        return w

    def show(self, c: dict, cid: int, message: str = "") -> None:
        """The folder as this browser's role and the lab's mode say."""
        r = self.roles
        role = r.role_of(cid)
        demo = r.demo
        steer = RANK[role] >= RANK["clinician"]
        name = r.name_of(cid)
        logged = bool(name) and cid in r.sessions
        who = "" if not logged or name == PASSCODE_ACCOUNT else f" as **{_esc(name)}**"
        if message and not logged:
            text = f"role: **viewer** — {_esc(message)}"
        else:
            text = f"role: **{role}**{who} " + ("(may steer)" if steer else "(watch only)")
        c["role"].content = text
        c["demo"].visible = demo
        c["code"].visible = c["unlock"].visible = demo and not logged
        c["name"].visible = c["password"].visible = c["login"].visible = not demo and not logged
        c["lock"].visible = logged
        c["audit"].visible = steer
        admin = role == "admin"
        c["accounts"].visible = c["revoke_name"].visible = c["revoke"].visible = admin
        if admin and r.accounts is not None:
            c["accounts"].content = "**accounts**: " + ", ".join(
                f"{_esc(n)} ({_esc(ro)})" for n, ro, _ in r.accounts.list())
        self._shown.pop(cid, None)

    # ------------------------------------------------------------------ node thread
    def handle(self, op: str, cid: int, arg, c: dict | None, address: str) -> None:
        r = self.roles
        if op == "login" and c is not None:
            name, secret = arg
            c["code"].value = ""
            c["password"].value = ""
            ok, why = r.login(cid, secret or "", name=name or "", address=address)
            actor = r.name_of(cid) if ok else (PASSCODE_ACCOUNT if r.demo else str(name or "")[:64])
            if ok:
                self.audit.record("login", actor=actor, role=why, address=address, reason="logged in")
            else:
                self.audit.record("lockout" if "locked out" in why else "login_failed", ok=False, reason=why,
                                  actor=actor, address=address)
            self.show(c, cid, "" if ok else why)
        elif op == "logout":
            s = r.logout(cid)
            if s is not None:
                self.audit.record("logout", actor=s.name, role=s.role, address=address, reason="logged out")
            if c is not None:
                self.show(c, cid)
        elif op == "revoke" and c is not None:
            target = str(arg or "").strip().lower()
            if not r.is_admin(cid):
                self.audit.record("user_revoke", ok=False, actor=r.name_of(cid), role=r.role_of(cid),
                                  address=address, key=target[:64], reason="only an admin may revoke accounts")
                return
            try:
                old = r.accounts.revoke(target)
            except AccountError as e:
                self.audit.record("user_revoke", ok=False, actor=r.name_of(cid), role="admin", address=address,
                                  key=target[:64], reason=str(e))
                c["accounts"].content = f"**revoke**: {_esc(e)}"
                return
            self.audit.record("user_revoke", actor=r.name_of(cid), role="admin", address=address, key=target,
                              old=old, reason="account revoked from the dashboard")
            c["revoke_name"].value = ""
            self.show(c, cid)

    def expire(self, clients: dict, addresses: dict) -> None:
        """End idle and revoked sessions, and tell their browsers."""
        for cid, s, why in self.roles.expire():
            self.audit.record("idle_logout" if why.startswith("idle") else "session_ended", actor=s.name,
                              role=s.role, address=addresses.get(cid, ""), reason=why)
            c = clients.get(cid)
            if c is not None:
                self.show(c, cid, f"logged out: {why}")

    # ------------------------------------------------------------------ audit display
    def note(self, entry) -> None:
        self.recent.append(entry)
        self._recent_v += 1

    def refresh(self, clients: dict) -> None:
        """The newest audit entries, to clinicians only (at the status rate)."""
        rows = list(self.recent)[-SHOWN:]
        md = "**audit** (newest last)\n\n" + "\n".join(
            f"- {datetime.fromtimestamp(e.wall_time, timezone.utc).strftime('%H:%M:%S')} {_esc(e.source)} "
            f"{_esc(e.event)} {'ok' if e.ok else '**refused**'} {_esc(e.actor)} {_esc(e.key)} "
            f"{_esc(e.reason)[:120]}" for e in rows) if rows else "**audit**: no entries yet"
        for cid, c in clients.items():
            if not self.roles.is_clinician(cid):
                if c["audit"].visible:
                    self.show(c, cid)
                continue
            if self._shown.get(cid) != (self._recent_v,):
                self._shown[cid] = (self._recent_v,)
                c["audit"].content = md
