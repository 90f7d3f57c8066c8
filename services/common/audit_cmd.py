"""``swingsafe audit``: print or filter the lab's audit log (``{state folder}/audit.jsonl``)."""
from __future__ import annotations

import time
from datetime import datetime, timezone

import msgspec

from services.common.audit import FILE, read
from services.common.auth import state_dir
from services.common.errors import UserError

HELP = "print or filter the audit log (logins, parameter changes, recordings, accounts)"


def add_arguments(p) -> None:
    p.add_argument("--state-dir", help="the lab's state folder (default $SWINGSAFE_STATE_DIR or recordings/.lab)")
    p.add_argument("--file", help="an audit.jsonl to read instead")
    p.add_argument("--event", action="append", help="only these events (repeatable): login, login_failed, "
                   "param_set, record_start, ...")
    p.add_argument("--actor", help="only entries whose actor contains this")
    p.add_argument("--key", help="only this parameter key (or account, for account events)")
    p.add_argument("--source", help="only entries written by this process (dashboard, planning, cli, ...)")
    p.add_argument("--refused", action="store_true", help="only refused actions")
    p.add_argument("--since", type=float, metavar="S", help="only the last S seconds")
    p.add_argument("--last", type=int, metavar="N", help="only the newest N entries")
    p.add_argument("--json", action="store_true", help="JSON lines, as stored")


def _line(e) -> str:
    when = datetime.fromtimestamp(e.wall_time, timezone.utc).isoformat(timespec="milliseconds")
    parts = [when, e.source, e.event, "ok" if e.ok else "REFUSED"]
    if e.actor:
        parts.append(f"by {e.actor}" + (f" ({e.role})" if e.role else ""))
    if e.address:
        parts.append(f"from {e.address}")
    if e.key:
        parts.append(e.key + (f": {e.old!r} -> {e.new!r}" if e.event == "param_set" else ""))
    if e.reason:
        parts.append(f"— {e.reason}")
    return " ".join(parts)


def run(args, cfg) -> int:
    path = args.file or (state_dir(args.state_dir) / FILE)
    try:
        entries = list(read(path))
    except OSError as e:
        raise UserError(f"{path}: {e.strerror}") from None
    now = time.time()
    out = [e for e in entries
           if (not args.event or e.event in args.event) and (not args.actor or args.actor in e.actor)
           and (not args.key or e.key == args.key) and (not args.source or e.source == args.source)
           and (not args.refused or not e.ok) and (args.since is None or now - e.wall_time <= args.since)]
    if args.last is not None:
        out = out[-args.last:] if args.last > 0 else []
    enc = msgspec.json.Encoder()
    for e in out:
        print(enc.encode(e).decode() if args.json else _line(e))
    return 0
