"""What ``swingsafe up`` tells the operator and the service manager.

* the banner (services, router, logs), then the dashboard's real URL and the clinician
  passcode once the dashboard accepts connections (:class:`DashboardAnnouncer`);
* readiness at that moment (without a dashboard: once the router listens and the services
  are started): ``READY=1`` to systemd through ``$NOTIFY_SOCKET`` (:func:`sd_notify`, the
  protocol itself, no library), and the URL in the state folder's ``lab.json``;
* ``STOPPING=1`` when it stops.
"""
from __future__ import annotations

import os
import socket
import sys
from pathlib import Path


def sd_notify(message: str) -> bool:
    """Send ``message`` (``"READY=1"``, ...) to the service manager; False when there is none."""
    addr = os.environ.get("NOTIFY_SOCKET", "")
    if not addr or addr[0] not in "/@":
        return False
    if addr[0] == "@":                       # abstract namespace
        addr = "\0" + addr[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.setblocking(False)             # a listener that stopped reading must not hold up the lab
            s.sendto(message.encode(), addr)
        return True
    except OSError:
        return False


def _accepts(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """The port answers an HTTP request (a bare connect would leave a failed handshake in viser's log)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(f"GET / HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
            return s.recv(16).startswith(b"HTTP/")
    except OSError:
        return False


class DashboardAnnouncer:
    """The dashboard's real address, printed (with the passcode) once it accepts connections.

    The port comes from the dashboard itself: its heartbeat (``status/dashboard``,
    ``counters.port``), or else the line ``dashboard: serving on URL`` in its log; viser takes
    the next free port when the one asked for is busy.  :meth:`poll` returns the URL once,
    when that port accepts a TCP connection; again if a restarted dashboard moved.
    """

    SERVING = "dashboard: serving on "

    def __init__(self, plan, log_file: Path | None = None):
        self.plan = plan
        self.log_file = log_file
        self.port: int | None = None          # reported by the dashboard
        self.announced: int | None = None
        try:                                  # the log is appended to: earlier runs' lines are not this one's
            self._log_pos = log_file.stat().st_size if log_file is not None else 0
        except OSError:
            self._log_pos = 0

    def on_status(self, st) -> None:
        if st.service == "dashboard":
            p = (st.counters or {}).get("port")
            if p and 0 < p < 65536:
                self.port = int(p)

    def _from_log(self) -> None:
        f = self.log_file
        if f is None or not f.exists():
            return
        try:
            with open(f, "rb") as fh:
                fh.seek(self._log_pos)
                chunk = fh.read(1 << 16)
        except OSError:
            return
        cut = chunk.rfind(b"\n") + 1          # whole lines only
        self._log_pos += cut
        for ln in chunk[:cut].decode(errors="replace").splitlines():
            if self.SERVING in ln:
                try:
                    self.port = int(ln.rsplit(":", 1)[1].strip().rstrip("/"))
                except ValueError:
                    pass

    def poll(self) -> str | None:
        self._from_log()
        if self.port is None or self.port == self.announced:
            return None
        if not _accepts(self.plan.dashboard_host, self.port):
            return None
        self.announced = self.port
        return self.plan.url_for(self.port)


class Announcer:
    """The banner, the URL and passcode, readiness; ``lock`` (a :class:`~services.lab.state.LabLock`)
    gets the URL so that ``status`` and a second ``up`` can name it."""

    def __init__(self, plan, lock=None):
        self.plan = plan
        self.lock = lock
        self.dash = DashboardAnnouncer(plan, plan.log_dir / "dashboard.log") if "dashboard" in plan.services else None
        self.url = ""
        self.ready = False
        self.passcode = (f"  clinician passcode: {plan.passcode}"
                         + ("  (new; kept in " + str(plan.state / "passcode") + ")" if plan.passcode_created else ""))

    def on_status(self, st) -> None:
        if self.dash is not None:
            self.dash.on_status(st)

    def banner(self) -> None:
        plan = self.plan
        print(f"SwingSafe lab: {len(plan.services)} services on rig {', '.join(plan.rigs)}, router {plan.endpoint} "
              f"(security: {plan.security})", flush=True)
        if self.dash is None:
            print(self.passcode, flush=True)
        else:
            print("  dashboard: starting (its address and the passcode follow once it accepts connections)",
                  flush=True)
        if plan.gp_train:
            print(f"  training the GP model of the default user (first start only, about 30 s) into "
                  f"{plan.gp_model}; the rig starts walking when it is ready", flush=True)
        print(f"  logs: {plan.log_dir}    Ctrl-C stops everything", flush=True)
        if self.dash is None:
            self._ready()

    def poll(self) -> None:
        """Print the dashboard's URL (and, the first time, the passcode) once it accepts connections."""
        if self.dash is None:
            return
        url = self.dash.poll()
        if url is None:
            return
        first = not self.ready
        print(f"  dashboard: {url}" + ("" if first else "  (the restarted dashboard moved)"), flush=True)
        self.url = url
        if first:
            print(self.passcode, flush=True)
        self._ready()

    def _ready(self) -> None:
        if self.lock is not None:
            self.lock.update(url=self.url)      # before READY=1: who waits for it then reads the URL
        if not self.ready:
            self.ready = True
            sd_notify("READY=1\nSTATUS=" + (f"dashboard {self.url}" if self.url else "running"))
        else:
            sd_notify(f"STATUS=dashboard {self.url}")

    def stopping(self) -> None:
        sd_notify("STOPPING=1")

    def say(self, text: str, error: bool = False) -> None:
        print(f"swingsafe up: {text}", file=sys.stderr if error else sys.stdout, flush=True)
