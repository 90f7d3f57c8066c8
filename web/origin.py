"""The dashboard's handshake guard: Host and Origin checks, and each browser's source address.

viser 1.1.1 has no authentication and no hook on its HTTP/websocket handshake: it calls
``websockets.asyncio.server.serve(handler, host, port, process_request=...)`` from its server
thread.  :meth:`HandshakeGuard.installed` replaces that function for the few milliseconds in which
``viser.ViserServer(...)`` starts (and puts it back), wrapping

* ``process_request``: every HTTP request and websocket upgrade must name an allowed ``Host``
  (``dashboard.allowed_hosts``; defends against DNS rebinding) and, when a browser sends an
  ``Origin``, the page's own origin or one of ``dashboard.allowed_origins`` (defends against
  cross-site websocket hijacking: another site's page in a lab browser opening our websocket).
  A refusal is a 403 before any viser message is exchanged, and is audited (rate-limited);
* the connection handler: it puts the connection's peer address (``X-Forwarded-For`` only from
  ``dashboard.trusted_proxies``) into a context variable that viser's client-connect callbacks
  inherit, so the lockout can count per source address (:func:`current_peer`).

The proxy (``deploy/nginx-dashboard.conf``) makes the same Origin check, so a dashboard behind it
is guarded twice.  If a viser upgrade stops calling ``serve`` this way, :attr:`active` stays
False and the dashboard says so in its log and status (counter ``origin_guard``) — it is tested.
"""
from __future__ import annotations

import contextlib
import contextvars
import http
import ipaddress
import logging
import time
from urllib.parse import urlsplit

import websockets.asyncio.server as ws_server

log = logging.getLogger("swingsafe.dashboard.origin")
_peer: contextvars.ContextVar[dict | None] = contextvars.ContextVar("swingsafe_peer", default=None)
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1")


def current_peer() -> dict:
    """In a viser async callback of a connection: {"address", "origin", "host"} ({} elsewhere)."""
    return _peer.get() or {}


def _split(csv: str) -> list[str]:
    return [x.strip() for x in (csv or "").split(",") if x.strip()]


def _hostname(netloc: str) -> str:
    try:
        return (urlsplit("//" + netloc).hostname or "").lower()
    except ValueError:
        return ""


class HandshakeGuard:
    def __init__(self, allowed_hosts: str = "", allowed_origins: str = "", trusted_proxies: str = "",
                 bind_host: str = "", audit=None):
        hosts = set(DEFAULT_HOSTS) | {h.lower().strip("[]") for h in _split(allowed_hosts)}
        if bind_host and bind_host not in ("0.0.0.0", "::", ""):
            hosts.add(bind_host.lower())
        self.any_host = "*" in hosts
        self.hosts = hosts
        self.origins = {o.rstrip("/").lower() for o in _split(allowed_origins)}
        self.proxies = []
        for p in _split(trusted_proxies):
            try:
                self.proxies.append(ipaddress.ip_network(p, strict=False))
            except ValueError:
                log.warning("dashboard.trusted_proxies: %r is not an address or network; ignored", p)
        self.audit = audit
        self.route = None            # (connection, request) -> Response | None: the dashboard's own pages
        self.active = False          # set when viser's serve() went through us
        self.refused = 0
        self._audited: dict[str, float] = {}

    # ------------------------------------------------------------------ checks
    def why_refused(self, host: str, origin: str | None) -> str:
        """'' if a request with these headers may proceed, else the reason."""
        hn = _hostname(host)
        if not self.any_host and hn not in self.hosts:
            return f"Host {host!r} is not one of dashboard.allowed_hosts"
        if origin is None:
            return ""          # not a browser (a browser always sends Origin on a websocket)
        o = origin.rstrip("/").lower()
        if o in self.origins:
            return ""
        parts = urlsplit(o)
        if o != "null" and parts.netloc and parts.netloc == host.lower() and parts.scheme in ("http", "https"):
            return ""          # the page's own origin
        return f"Origin {origin!r} is not this dashboard's (Host {host!r}) nor in dashboard.allowed_origins"

    def peer(self, connection, headers) -> str:
        addr = connection.remote_address[0] if connection.remote_address else ""
        try:
            ip = ipaddress.ip_address(addr)
        except ValueError:
            return addr
        if any(ip in n for n in self.proxies):
            fwd = headers.get("X-Forwarded-For", "")
            if fwd:
                return fwd.split(",")[-1].strip()     # the address the trusted proxy saw
        return addr

    # ------------------------------------------------------------------ hooks
    def _process_request(self, inner):
        def process_request(connection, request):
            hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
            if len(hosts) != 1 or len(origins) > 1:
                why = "one Host and at most one Origin header, please"
                host, origin = ",".join(hosts), ",".join(origins)
            else:
                host, origin = hosts[0], (origins[0] if origins else None)
                why = self.why_refused(host, origin)
            if why:
                self.refused += 1
                self._audit_refusal(self.peer(connection, request.headers), why, origin or "")
                return connection.respond(http.HTTPStatus.FORBIDDEN, "forbidden: " + why + "\n")
            if self.route is not None:       # the dashboard's own pages (web/sessions.py), after the check
                r = self.route(connection, request)
                if r is not None:
                    return r
            return inner(connection, request) if inner is not None else None
        return process_request

    def _handler(self, inner):
        async def handler(connection):
            req = connection.request
            _peer.set({"address": self.peer(connection, req.headers), "origin": req.headers.get("Origin", ""),
                       "host": req.headers.get("Host", "")})
            await inner(connection)
        return handler

    def _audit_refusal(self, address: str, why: str, origin: str) -> None:
        now = time.monotonic()
        if now - self._audited.get(address, -1e9) < 10.0:
            return                     # a flood of refused handshakes must not flood the audit log
        self._audited[address] = now
        log.warning("refused a connection from %s: %s", address, why)
        if self.audit is not None:
            self.audit.record("origin_refused", ok=False, reason=why, address=address, new=origin[:200])

    @contextlib.contextmanager
    def installed(self):
        """Around ``viser.ViserServer(...)``: its serve() call goes through the guard."""
        orig = ws_server.serve
        guard = self

        def serve(handler, *args, **kw):
            kw["process_request"] = guard._process_request(kw.get("process_request"))
            guard.active = True
            return orig(guard._handler(handler), *args, **kw)

        ws_server.serve = serve
        try:
            yield self
        finally:
            ws_server.serve = orig
