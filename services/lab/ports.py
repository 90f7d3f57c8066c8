"""Loopback ports for ``up``: free or not, who holds one (from /proc), wait until one listens."""
from __future__ import annotations

import os
import socket
import time


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def wait_port(port: int, timeout_s: float, should_stop=lambda: False) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not should_stop():
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def _socket_inodes(port: int) -> set[str]:
    """Inodes of the TCP sockets bound to ``port`` (any address, IPv4 and IPv6)."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                rows = f.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            if len(cols) > 9 and int(cols[1].rsplit(":", 1)[1], 16) == port and cols[9] != "0":
                out.add(cols[9])
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def holder(port: int) -> str:
    """``"pid 123 (python -m ...)"`` for the process holding ``port``, or ``""`` when /proc does not tell."""
    inodes = _socket_inodes(port)
    if not inodes:
        return ""
    want = {f"socket:[{i}]" for i in inodes}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fds = os.listdir(f"/proc/{d}/fd")
        except OSError:                      # another user's process, or gone
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{d}/fd/{fd}") in want:
                    cmd = _cmdline(int(d))
                    return f"pid {d} ({cmd[:80]})" if cmd else f"pid {d}"
            except OSError:
                continue
    return ""


def in_use(what: str, port: int, hint: str) -> str:
    """The one line that refuses a busy port: which port, who holds it where /proc says, what to do."""
    who = holder(port)
    return f"{what}: port {port} on 127.0.0.1 is in use" + (f" by {who}" if who else "") + f"; {hint}"
