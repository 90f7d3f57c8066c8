"""``swingsafe users``: the dashboard's clinician accounts (issue 16).

``swingsafe users add NAME --role viewer|clinician|admin`` asks for the password twice (or reads
one line from stdin with ``--password-stdin``; ``--generate`` makes one and prints it once),
``users list``, ``users revoke NAME``, ``users role NAME ROLE``.  Accounts live in the lab's state
folder (``users.json``, salted scrypt hashes, 0600); the dashboard re-reads it, so a revocation
or role change ends a logged-in session at once.  Every change goes to the audit log.  Once
one account exists the demo passcode no longer logs anybody in.
"""
from __future__ import annotations

import getpass
import os
import secrets
import sys
from datetime import datetime, timezone

from services.common.audit import AuditLog
from services.common.auth import state_dir
from services.common.errors import UserError
from web.auth import NAME_RE, PASSCODE_ACCOUNT, ROLES, AccountError, Accounts

HELP = "clinician accounts of the dashboard: add, list, revoke, role"


def add_arguments(p) -> None:
    p.add_argument("--state-dir", help="the lab's state folder (default $SWINGSAFE_STATE_DIR or recordings/.lab)")
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    a = sub.add_parser("add", help="add an account")
    a.add_argument("account")
    a.add_argument("--role", required=True, choices=ROLES)
    g = a.add_mutually_exclusive_group()
    g.add_argument("--password-stdin", action="store_true", help="read the password from one line of stdin")
    g.add_argument("--generate", action="store_true", help="generate a password and print it once")
    sub.add_parser("list", help="list the accounts")
    r = sub.add_parser("revoke", help="remove an account (its sessions end)")
    r.add_argument("account")
    c = sub.add_parser("role", help="change an account's role")
    c.add_argument("account")
    c.add_argument("new_role", choices=ROLES)


def _password(args) -> str:
    if args.generate:
        pw = secrets.token_urlsafe(12)
        print(f"password for {args.account} (shown once): {pw}")
        return pw
    if args.password_stdin:
        return sys.stdin.readline().rstrip("\n")
    pw = getpass.getpass(f"password for {args.account}: ")
    if getpass.getpass("again: ") != pw:
        raise UserError("the two passwords differ")
    return pw


def run(args, cfg) -> int:
    folder = state_dir(args.state_dir)
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    acc = Accounts(folder)
    audit = AuditLog("cli", folder)
    who = os.environ.get("USER", "") or str(os.getuid())
    try:
        if args.action == "add":
            if not NAME_RE.match(args.account) or args.account == PASSCODE_ACCOUNT:
                acc.add(args.account, "x" * 64, args.role)      # raises with the reason, before any prompt
            acc.add(args.account, _password(args), args.role)
            audit.record("user_add", actor=who, key=args.account, new=args.role, reason=f"role {args.role}")
            print(f"account {args.account} added ({args.role})")
        elif args.action == "list":
            rows = acc.list()
            if not rows:
                print("no accounts: the dashboard accepts the demo passcode")
            for name, role, created in rows:
                when = datetime.fromtimestamp(created, timezone.utc).isoformat(timespec="seconds") if created else "-"
                print(f"{name:<24} {role:<10} added {when}")
        elif args.action == "revoke":
            old = acc.revoke(args.account)
            audit.record("user_revoke", actor=who, key=args.account, old=old, reason="account revoked")
            print(f"account {args.account} revoked")
        elif args.action == "role":
            old = acc.set_role(args.account, args.new_role)
            audit.record("role_change", actor=who, key=args.account, old=old, new=args.new_role,
                         reason=f"{old} -> {args.new_role}")
            print(f"account {args.account}: {old} -> {args.new_role}")
    except AccountError as e:
        if args.action in ("add", "role", "revoke"):
            audit.record(f"user_{args.action}" if args.action != "role" else "role_change", ok=False,
                         actor=who, key=str(args.account), reason=str(e))
        raise UserError(str(e)) from None
    return 0
