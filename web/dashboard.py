"""The clinician's dashboard: ``swingsafe service dashboard`` (issue 7).

One viser server, one zenoh session.  Anyone who reaches the page watches; the clinician role
(an account, or the demo passcode, checked on the server per browser: :mod:`web.auth`,
:mod:`web.login`) is needed to steer: change parameters, start or stop a recording, switch the
rig, open a replay (:mod:`web.controls`).  Every such action, accepted or refused, and every
login goes to the audit log (:mod:`services.common.audit`).  The websocket handshake checks Host
and Origin (:mod:`web.origin`).  Text rendering is in :mod:`web.render`.

Lean by construction:

* zenoh callbacks only queue bytes; the pose streams (``estimate/batch``, ``truth/batch``: 1 kHz
  samples in 10-sample batches at 100 Hz) keep their newest batch, and their samples are kept
  at ``dashboard.history_hz`` of rig time for traces and angle histories;
* :meth:`DashboardNode.tick` (``dashboard.scene_hz``, 40 Hz) decodes, updates the scene only when
  something changed, the panels at most at ``dashboard.panel_hz``, the status text at
  ``dashboard.status_hz``, batches each round in ``server.atomic()`` and flushes it at once.
  After a stall the runtime runs missed ticks back to back; those do not redraw (one scene update
  per half period at most), so a page that was starved is not flooded when it wakes up.

Latency: the header carries ``<span id="ss-est" data-t=… data-recv=… data-sent=…>`` with the rig
time of the estimate on screen, its receive wall time and the wall time it was sent to the page;
the browser tests read it to measure estimate/leg → page.
"""
from __future__ import annotations

import math
import queue
import time
from pathlib import Path

import msgspec
import viser

from schemas import topics
from services.common.audit import AuditLog
from services.common.auth import Signer, lab_secret, state_dir
from services.common.leg_model import LegModel, LegParams
from services.common.runtime import Node
from web.auth import Accounts, Roles, new_passcode
from web.inbound import POSE, Inbound, _Latest
from web.controls import Controls
from web.login import Login
from web.origin import HandshakeGuard, current_peer
from web.panels import Panels
from web.recording import RecorderState, Replay
from web.render import header_html, status_html
from web.scene import LegScene
from web.sessions import Sessions
from web.state import LabView
from web.tuning import Tuning

class DashboardNode(Inbound, Node):
    name = "dashboard"
    tick_hz = 30.0

    def __init__(self, bus, cfg, **kw):
        super().__init__(bus, cfg, **kw)
        self.tick_hz = float(self.cfg["dashboard.scene_hz"])

    # ================================================================== setup
    def setup(self) -> None:
        cfg = self.cfg
        passcode = cfg["dashboard.passcode"]
        if not passcode:
            passcode = new_passcode()
            print(f"dashboard: clinician passcode (printed once): {passcode}", flush=True)
        state = state_dir(cfg["dashboard.state_dir"] or None)
        state.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.audit = AuditLog("dashboard", state, rig=self.rig, publish=self._publish_audit)
        self.roles = Roles(passcode, cfg["dashboard.max_login_failures"], cfg["dashboard.lockout_s"],
                           accounts=Accounts(state), lockout_path=state / "lockout.json",
                           idle_timeout_s=float(cfg["dashboard.idle_timeout_s"]))
        self.secret = lab_secret()
        self.signer = None
        if self.secret is None:
            self.log.warning("no %s: parameter changes and recording control are disabled", "SWINGSAFE_LAB_SECRET")
        else:   # one sender per dashboard instance; its counter survives restarts (state/auth/)
            sender = cfg["dashboard.sender"] or f"dashboard@{self.rig}"
            self.signer = Signer(self.secret, sender, state / "auth" / f"sender-{sender}.counter")
        self.stale_after = float(cfg["runtime.stale_after_s"])
        self.rigs = [r.strip() for r in cfg["dashboard.rigs"].split(",") if r.strip()]
        if self.rig not in self.rigs:
            self.rigs.insert(0, self.rig)
        self.rec_dir = Path(cfg["dashboard.recordings_dir"])
        self.model = LegModel(LegParams.from_config(cfg))
        self.view = LabView(self.rig)
        self.replay: Replay | None = None
        self.replay_view: LabView | None = None
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.latest = {n: _Latest() for n in POSE}
        self.fed_seq = {n: 0 for n in POSE}
        self.rx = {n: 0 for n in POSE}
        self.rec_state: RecorderState | None = None
        self.rec_state_wall = -math.inf
        self._subs: list = []
        self.addresses: dict[int, str] = {}        # client → source address (lockout, audit)
        self._replay_t = 0.0
        self._levels: dict[str, tuple[str, float]] = {}   # service → (health level, wall time it began)
        self._pubs: dict[str, object] = {}
        self._next = {"panel": 0.0, "status": 0.0, "query": 0.0, "sessions": 0.0}
        self.est_rate = 0.0
        self._rate_n, self._rate_t = 0, time.monotonic()
        self._scene_gap = 0.5 / float(cfg["dashboard.scene_hz"])
        self._history_gap = 1.0 / float(cfg["dashboard.history_hz"]) - 1e-9
        self._kept_t: dict[str, float] = {}
        self._scene_at = -math.inf

        self.sessions = Sessions(self)
        self.sessions.refresh(force=True)          # the first page already lists the folder
        self._was_recording = False
        self.guard = HandshakeGuard(cfg["dashboard.allowed_hosts"], cfg["dashboard.allowed_origins"],
                                    cfg["dashboard.trusted_proxies"], cfg["dashboard.host"], self.audit)
        self.guard.route = self.sessions.route
        with self.guard.installed():
            self.server = viser.ViserServer(host=cfg["dashboard.host"], port=int(cfg["dashboard.port"]),
                                            label="SwingSafe", verbose=False)
        if not self.guard.active:
            self.log.error("the Host/Origin guard is not in viser's handshake (viser changed?): rely on the proxy")
        self.port = self.server.get_port()
        self.url = f"http://{cfg['dashboard.host']}:{self.port}"
        self.log.info("dashboard on %s (rig %s)", self.url, self.rig)
        print(f"dashboard: serving on {self.url}", flush=True)
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        # a side view (toe clearance is vertical) of the step frame, which spans about x = -0.8 (hip
        # before re-anchoring) to +1.2 m (toe at landing); the camera looks right of its middle so that
        # range sits left of the control panel, which covers the right third of the window
        self.server.initial_camera.position = (0.9, -1.85, 0.8)
        self.server.initial_camera.look_at = (0.9, 0.0, 0.42)
        self.header = gui.add_html(header_html(self), order=0)
        self.status_html = gui.add_html("", order=2)
        self.scene = LegScene(self.server.scene, self.model)
        self.panels = Panels(gui, order=10.0)
        self.tuning = Tuning(self.roles, self._publish_param, self.secret, sign=self._sign, audit=self._audit_param)
        self.login = Login(self.roles, self.audit, self.inbox)
        self.controls = Controls(self)
        self.server.on_client_connect(self._on_connect_peer)      # async: runs first, in the connection's context
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(lambda c: self.inbox.put(("gone", c.client_id, None)))
        self._subscribe(self.rig)

    # ================================================================== bus (publishing; taking: web.inbound)
    def _publish_param(self, service: str, req) -> None:
        self._publisher(topics.params_set_key(self.rig, service)).put(msgspec.json.encode(req))

    def _publish_audit(self, entry) -> None:
        self._publisher(topics.audit_key(self.rig, "dashboard")).put(msgspec.json.encode(entry))
        self.login.note(entry)

    def session_of(self, cid: int) -> str:
        """The signed ``session`` of a browser's request: account and viser client (in every audit entry)."""
        return f"{self.roles.name_of(cid)}#{cid}"

    def _sign(self, key: str, value, cid: int, target: str):
        self.roles.touch(cid)
        return self.signer.request(key, value, self.rig, session=self.session_of(cid), target=target)

    def _audit_param(self, cid: int, key: str, value, why: str) -> None:
        self.audit.record("param_set", ok=False, reason=why, actor=self.roles.name_of(cid),
                          role=self.roles.role_of(cid), address=self.addresses.get(cid, ""), key=key, new=value)

    # ================================================================== GUI per client
    async def _on_connect_peer(self, client) -> None:
        """Runs inline in the connection's task, which carries its source address (web.origin)."""
        self.addresses[client.client_id] = current_peer().get("address", "")

    def _on_connect(self, client) -> None:
        self.inbox.put(("hello", client.client_id, self.controls.build(client, self.login)))

    def _handle_inbox(self) -> None:
        while True:
            try:
                op, cid, arg = self.inbox.get_nowait()
            except queue.Empty:
                return
            try:
                self._handle(op, cid, arg)
            except Exception as e:  # noqa: BLE001 - one bad click must not kill the dashboard
                self.errors += 1
                self.last_error = f"{op}: {type(e).__name__}: {e}"[:300]
                self.log.exception("GUI action %s failed", op)

    def _handle(self, op: str, cid, arg) -> None:
        clients = self.controls.clients
        if op == "hello":
            clients[cid] = arg
            self.tuning.build(arg["client"], order=100)
            self.login.show(arg, cid)
            if self.rec_state is not None:
                self.controls.show_recorder(self.rec_state)
                arg["rec_msg"].content = self.controls._rec_text
        elif op == "gone":
            clients.pop(cid, None)
            self.sessions.forget(cid)
            self.roles.forget(cid)            # the session ends; failed attempts are kept (lockout.json)
            self.tuning.forget(cid)
            self.addresses.pop(cid, None)
        elif op in ("login", "logout", "revoke"):
            self.login.handle(op, cid, arg, clients.get(cid), self.addresses.get(cid, ""))
            self._next["sessions"] = 0.0         # links appear or go at once
        elif op == "ss_served":
            what, rel = arg
            self.audit.record(f"session_{what}", reason=f"served {rel}", actor=self.roles.name_of(cid),
                              role=self.roles.role_of(cid), address=self.addresses.get(cid, ""))
        else:
            self.controls.handle(op, cid, arg)

    def switch_rig(self, rig: str) -> None:
        self.log.info("switching to rig %s", rig)
        self._unsubscribe()
        self.rig = rig
        self.audit.rig = rig
        self.view = LabView(rig)
        self.latest = {n: _Latest() for n in POSE}
        self.fed_seq = {n: 0 for n in POSE}
        self._kept_t.clear()
        self.q = queue.SimpleQueue()
        self.tuning.reset()
        self.rec_state = None
        self.redraw()
        self._subscribe(rig)

    def redraw(self) -> None:
        """Scene and panels drawn again in full at the next tick (live ↔ replay, rig switch)."""
        self.scene._version = self.panels._version = -1

    # ================================================================== tick
    def tick(self) -> None:
        # a failure (a drawing bug; or viser's AsyncMessageBuffer.push, which sets an asyncio.Event from
        # this thread and can race the event loop: "deque mutated during iteration") is the runtime's to
        # count and report (status degraded until a tick succeeds again); the next tick redraws
        self._tick()

    def _tick(self) -> None:
        self._drain()
        self._handle_inbox()
        self.tuning.process()
        now = time.monotonic()
        shown = self.replay_view if self.replay_view is not None else self.view
        self._sessions_tick(now)
        if not self.server.get_clients():
            # nobody watching: keep the view current (above) but draw nothing; a page that connects
            # gets the newest scene at the next tick (the scene and panels redraw on a version change)
            self._query_missing(now)
            return
        with self.server.atomic():
            changed = False
            if now - self._scene_at >= self._scene_gap:      # not in a catch-up burst
                changed = self.scene.update(shown)
                if changed:
                    self._scene_at = now
            if now >= self._next["panel"]:
                if self.panels.update(shown):
                    self._next["panel"] = now + 1.0 / float(self.cfg["dashboard.panel_hz"])
            if changed:
                self.header.content = header_html(self, shown)
            if now >= self._next["status"]:
                self._next["status"] = now + 1.0 / float(self.cfg["dashboard.status_hz"])
                self._rate_tick(now)
                self.status_html.content = status_html(self, shown)
                self.login.expire(self.controls.clients, self.addresses)
                self.login.refresh(self.controls.clients)
        if changed:
            self.server.flush()      # send this window now rather than after viser's 1/60 s windowing pause
        self._query_missing(now)

    def _sessions_tick(self, now: float) -> None:
        """Report jobs, and the Sessions list: read again when due, when a recording ended or a report
        finished; each browser's copy sent when it changed (web/sessions.py)."""
        if now < self._next["sessions"]:
            return
        self._next["sessions"] = now + 0.5
        recording = bool(self.rec_state is not None and self.rec_state.recording)
        ended = self.sessions.poll() or (self._was_recording and not recording)
        self._was_recording = recording
        self.sessions.refresh(force=ended)
        if self.controls.clients:
            self.sessions.show(self.controls.clients, self.roles.is_clinician)

    def _query_missing(self, now: float) -> None:
        """Ask again, every 2 s, for the parameters of services whose values are not known yet."""
        if now >= self._next["query"]:
            self._next["query"] = now + 2.0
            missing = [s for s, h in self.view.services.items() if h.alive and s not in self.tuning.known_services
                       and s in self.tuning.groups]
            if missing or not self.tuning.known_services:
                self._query_params(self.rig)

    def _rate_tick(self, now: float) -> None:
        dt = now - self._rate_t
        if dt >= 1.0:
            n = self.rx["estimate/leg"]          # samples (the batches' contents), not messages
            self.est_rate = (n - self._rate_n) / dt
            self._rate_n, self._rate_t = n, now

    # ================================================================== runtime hooks
    def counters(self) -> dict[str, float]:
        return {"port": float(self.port), "clients": float(len(self.server.get_clients())),
                "clinicians": float(self.roles.clinicians), "scene_updates": float(self.scene.updates),
                "panel_updates": float(self.panels.updates), "estimate_rx": float(self.latest["estimate/leg"].seq),
                "param_requests": float(self.tuning.sent), "refused_not_clinician": float(self.tuning.refused_locally),
                "origin_guard": float(self.guard.active), "handshakes_refused": float(self.guard.refused),
                "audit_failures": float(self.audit.failures),
                "sessions_listed": float(len(self.sessions.rows)), "sessions_list_ms": self.sessions.list_ms,
                "sessions_served": float(self.sessions.served),
                "queue": float(self.q.qsize())}

    def close(self) -> None:
        if getattr(self, "sessions", None) is not None:
            self.sessions.close()
        self._unsubscribe()
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        server = getattr(self, "server", None)
        if server is not None:
            server.stop()
