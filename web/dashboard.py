"""The clinician's dashboard: ``swingsafe service dashboard`` (issue 7).

One viser server, one zenoh session.  Anyone who reaches the page watches; the clinician role
(a passcode, checked on the server per browser) is needed to steer: change parameters, start or
stop a recording, switch the rig, open a replay.

Lean by construction:

* zenoh callbacks only queue bytes; 1 kHz pose topics keep their newest payload and queue samples
  at ``dashboard.history_hz`` (wall clock) for traces and angle histories;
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

import html
import math
import os
import queue
import time
from collections import deque
from pathlib import Path

import msgspec
import numpy as np
import viser
import zenoh

from schemas import topics
from schemas.messages import (EstimateLeg, GaitEvent, ParamState, PlanBounds, PlanTrajectory, PredictHip, Status,
                              TruthLeg, TruthTrip)
from services.common.auth import lab_secret
from services.common.leg_model import LegModel, LegParams
from services.common.runtime import Node
from web.auth import Roles, new_passcode
from web.panels import Panels
from web.recording import RecorderState, Replay, control_key, feed, make_control, state_key
from web.scene import LegScene
from web.state import LabView
from web.tuning import Tuning, fmt

EXPECTED = ("acquisition", "estimation", "prediction", "planning", "recorder")
POSE = ("estimate/leg", "truth/leg")
EVENTS = ("gait/events", "truth/trips", "predict/hip", "plan/trajectory", "plan/bounds")
DECODERS = {n: msgspec.json.Decoder(t) for n, t in {
    "estimate/leg": EstimateLeg, "truth/leg": TruthLeg, "gait/events": GaitEvent, "truth/trips": TruthTrip,
    "predict/hip": PredictHip, "plan/trajectory": PlanTrajectory, "plan/bounds": PlanBounds,
    "params": ParamState, "recorder": RecorderState}.items()}
LEVEL_COLOR = {"ok": "#1e7e34", "warn": "#b36b00", "dead": "#d00000", "unseen": "#888888"}


_status_dict = msgspec.json.Decoder(dict)


def decode_status(payload: bytes) -> Status:
    """A heartbeat; its ``t`` is NaN before a service's first input, which JSON carries as null."""
    d = _status_dict.decode(payload)
    if d.get("t") is None:
        d["t"] = math.nan
    return msgspec.convert(d, Status)


def _nan_for_null(x):
    if isinstance(x, list):
        return [math.nan if v is None else _nan_for_null(v) for v in x]
    if isinstance(x, dict):
        return {k: _nan_for_null(v) for k, v in x.items()}
    return x


def decode(name: str, payload: bytes):
    """Strict decode; on failure, once more with JSON null read as NaN (NaN goes on the wire as null)."""
    try:
        return DECODERS[name].decode(payload)
    except msgspec.ValidationError:
        if name in POSE:
            raise
        return msgspec.convert(_nan_for_null(_status_dict.decode(payload)), DECODERS[name].type)


# viser draws the 3-D view in a div (position relative, z-index 0) that an IntersectionObserver watches:
# hidden, it is not drawn at all, while every message is still applied (GUI, panels, status stay live)
HIDE_SCENE_CSS = ('<style>div[style*="z-index: 0"]:has(> div > div > canvas) { display: none !important; }'
                  '</style>')


def masked_field_css(handle) -> str:
    """A ``<style>`` that shows one viser text field's characters as discs, like a password field.

    viser 1.1.1 has no password input (``add_text`` takes label, initial value, multiline,
    disabled, visible, hint; its client renders a plain Mantine ``TextInput`` with no ``type``).
    The CSS property ``-webkit-text-security`` obscures a text field in Chromium, Safari and
    Firefox (since 114).  The typed value still goes to the server (it must: the passcode is
    checked there) and is cleared from the field after each attempt; it is never echoed.  The
    field is found by its label, whose ``for`` is the element's uuid (the input has no id): the
    row that holds that label, and only that row.
    """
    uuid = handle._impl.uuid
    sel = f'.mantine-Flex-root:has(> * > * > label[for="{uuid}"]) input'
    return f"<style>{sel} {{ -webkit-text-security: disc; text-security: disc; }}</style>"


class _Latest:
    """Newest payload of a 1 kHz topic, written by zenoh's thread, read by the node's."""
    __slots__ = ("seq", "payload", "wall", "kept")

    def __init__(self) -> None:
        self.seq, self.payload, self.wall, self.kept = 0, b"", math.nan, -math.inf


class DashboardNode(Node):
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
        self.roles = Roles(passcode, cfg["dashboard.max_login_failures"], cfg["dashboard.lockout_s"])
        self.secret = lab_secret()
        if self.secret is None:
            self.log.warning("no %s: parameter changes and recording control are disabled", "SWINGSAFE_LAB_SECRET")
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
        self._clients: dict[int, dict] = {}
        self._replay_t = 0.0
        self._levels: dict[str, tuple[str, float]] = {}   # service → (health level, wall time it began)
        self._pubs: dict[str, object] = {}
        self._next = {"panel": 0.0, "status": 0.0, "query": 0.0}
        self.est_rate = 0.0
        self._rate_n, self._rate_t = 0, time.monotonic()
        self._scene_gap = 0.5 / float(cfg["dashboard.scene_hz"])
        self._scene_at = -math.inf

        self.server = viser.ViserServer(host=cfg["dashboard.host"], port=int(cfg["dashboard.port"]),
                                        label="SwingSafe", verbose=False)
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
        self.header = gui.add_html(self._header_html(), order=0)
        self.rig_select = gui.add_dropdown("rig", self.rigs, initial_value=self.rig, order=0.5,
                                           hint="which rig to watch (clinician only)")
        self.rig_select.on_update(lambda e: e.client and self.inbox.put(("rig", e.client.client_id, e.target.value)))
        self.status_html = gui.add_html("", order=2)
        self.scene = LegScene(self.server.scene, self.model)
        self.panels = Panels(gui, order=10.0)
        self.tuning = Tuning(self.roles, self._publish_param, self.secret)
        self._build_replay_gui(gui)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(lambda c: self.inbox.put(("gone", c.client_id, None)))
        self._subscribe(self.rig)

    # ================================================================== bus
    def _subscribe(self, rig: str) -> None:
        s = self.bus.session
        q = self.q
        period = 1.0 / float(self.cfg["dashboard.history_hz"])
        for name in POSE:
            lat = self.latest[name]

            def on_pose(sample, _n=name, _l=lat, _p=period):
                _l.seq += 1
                _l.payload = sample.payload.to_bytes()
                now = time.time()
                _l.wall = now
                if now - _l.kept >= _p:          # history at dashboard.history_hz, whatever the rig's rate
                    _l.kept = now
                    q.put((_n, _l.payload, now, _l.seq))
            self._subs.append(s.declare_subscriber(topics.key(rig, name), on_pose))
        for name in EVENTS:
            self._subs.append(s.declare_subscriber(
                topics.key(rig, name), lambda smp, _n=name: q.put((_n, smp.payload.to_bytes(), time.time(), 0))))
        for group, pattern in (("status", "status/*"), ("params", "params/*"), ("recorder", "recorder/state")):
            self._subs.append(s.declare_subscriber(
                topics.key(rig, pattern), lambda smp, _g=group: q.put((_g, smp.payload.to_bytes(), time.time(), 0))))
        self._subs.append(s.liveliness().declare_subscriber(
            topics.key(rig, "alive/*"),
            lambda smp: q.put(("alive", str(smp.key_expr), time.time(), int(smp.kind == zenoh.SampleKind.PUT))),
            history=True))
        self._query_params(rig)

    def _query_params(self, rig: str) -> None:
        def on_reply(reply, _q=self.q):
            if reply.ok is not None:
                _q.put(("params", reply.ok.payload.to_bytes(), time.time(), 0))
        try:
            self.bus.session.get(topics.key(rig, "params/*"), on_reply, timeout=2.0)
        except Exception as e:  # noqa: BLE001 - a failed query is retried later
            self.log.warning("params query failed: %s", e)

    def _unsubscribe(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - closing must not raise
                pass
        self._subs.clear()

    def _publisher(self, key: str):
        p = self._pubs.get(key)
        if p is None:
            p = self._pubs[key] = self.bus.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        return p

    def _publish_param(self, service: str, req) -> None:
        self._publisher(topics.params_set_key(self.rig, service)).put(msgspec.json.encode(req))

    def _drain(self) -> int:
        v = self.view
        n = 0
        while True:
            try:
                name, payload, wall, seq = self.q.get_nowait()
            except queue.Empty:
                break
            n += 1
            try:
                if name == "alive":
                    v.on_alive(payload.rsplit("/", 1)[-1], bool(seq), wall)
                    if seq:
                        self._next["query"] = 0.0     # a service (re)appeared: ask for its values
                    continue
                msg = decode_status(payload) if name == "status" else decode(name, payload)
            except (msgspec.DecodeError, msgspec.ValidationError, KeyError) as e:
                self.bus.drops.drop(name, str(e)[:200])
                continue
            if name in POSE:
                self.fed_seq[name] = max(self.fed_seq[name], seq)
                self.rx[name] += 1
                if name == "estimate/leg":
                    v.on_estimate(msg, wall, keep=True)
                else:
                    v.on_truth(msg)
            elif name == "status":
                v.on_status(msg, wall)
            elif name == "params":
                self.tuning.on_state(msg)
            elif name == "recorder":
                self.rec_state, self.rec_state_wall = msg, wall
                self._show_recorder(msg)
            else:
                feed(v, name, msg)
            self.handled += 1
        for name in POSE:          # the newest pose is always drawn, even between kept samples
            lat = self.latest[name]
            seq, payload, wall = lat.seq, lat.payload, lat.wall
            if seq > self.fed_seq[name] and payload:
                self.fed_seq[name] = seq
                try:
                    msg = DECODERS[name].decode(payload)
                except (msgspec.DecodeError, msgspec.ValidationError) as e:
                    self.bus.drops.drop(name, str(e)[:200])
                    continue
                if name == "estimate/leg":
                    v.on_estimate(msg, wall, keep=False)
                else:
                    v.on_truth(msg)
        return n

    # ================================================================== GUI per client
    def _on_connect(self, client) -> None:
        gui = client.gui
        cid = client.client_id
        view3d = gui.add_checkbox("3-D view", True, order=0.6,
                                  hint="off: this browser stops drawing the 3-D scene (a machine without "
                                       "graphics acceleration, or one that also runs the rig); panels and "
                                       "status stay live")
        view_css = gui.add_html("", order=0.61)
        view3d.on_update(lambda e: e.client and self.inbox.put(("view3d", cid, bool(e.target.value))))
        with gui.add_folder("Clinician", order=1, expand_by_default=True):
            role = gui.add_markdown("role: **viewer** (watch only)")
            code = gui.add_text("passcode", "", hint="the clinician passcode (printed by `swingsafe up`)")
            gui.add_html(masked_field_css(code))
            unlock = gui.add_button("Unlock clinician role")
            lock = gui.add_button("Lock", visible=False)
        unlock.on_click(lambda e: self.inbox.put(("login", cid, code.value)))
        lock.on_click(lambda e: self.inbox.put(("logout", cid, None)))
        with gui.add_folder("Recording", order=40, expand_by_default=False):
            sess = gui.add_text("session name", "session")
            notes = gui.add_text("notes", "", multiline=True)
            start = gui.add_button("Start recording", color="red")
            stop = gui.add_button("Stop recording")
            rec_msg = gui.add_markdown("")
        start.on_click(lambda e: self.inbox.put(("rec", cid, ("start", sess.value, notes.value))))
        stop.on_click(lambda e: self.inbox.put(("rec", cid, ("stop", "", ""))))
        self.inbox.put(("hello", cid, {"client": client, "role": role, "code": code, "unlock": unlock,
                                       "lock": lock, "rec_msg": rec_msg, "view_css": view_css}))

    @staticmethod
    def _recorder_text(rs: RecorderState) -> str:
        """What the Recording folder says under its buttons: the recorder's own state."""
        esc = html.escape
        if rs.error:
            txt = f"recorder error: {esc(rs.error)}"
        elif rs.recording:
            txt = f"● recording **{esc(rs.session)}**: {rs.messages} messages, {rs.bytes / 1e6:.1f} MB"
        else:
            txt = f"not recording; last saved {esc(rs.path)}" if rs.path else "not recording"
        if not rs.last_ok and rs.last_reason:
            txt += f" · last command refused: {esc(rs.last_reason)}"
        return txt

    def _show_recorder(self, rs: RecorderState) -> None:
        txt = self._recorder_text(rs)
        if txt == getattr(self, "_rec_text", None):
            return
        self._rec_text = txt
        for c in self._clients.values():
            c["rec_msg"].content = txt

    def _build_replay_gui(self, gui) -> None:
        with gui.add_folder("Replay a recording", order=60, expand_by_default=False):
            self.rp_file = gui.add_dropdown("recording", self._recordings() or ["(none)"])
            self.rp_refresh = gui.add_button("Refresh list")
            self.rp_open = gui.add_button("Open (clinician)")
            self.rp_slider = gui.add_slider("rig time (s)", 0.0, 1.0, 0.01, 0.0, disabled=True)
            self.rp_live = gui.add_button("Back to live")
            self.rp_msg = gui.add_markdown("")
        self.rp_refresh.on_click(lambda e: self.inbox.put(("rp_refresh", e.client_id, None)))
        self.rp_open.on_click(lambda e: self.inbox.put(("rp_open", e.client_id, self.rp_file.value)))
        self.rp_slider.on_update(lambda e: e.client and self.inbox.put(("rp_seek", e.client_id, e.target.value)))
        self.rp_live.on_click(lambda e: self.inbox.put(("rp_live", e.client_id, None)))

    def _recordings(self) -> list[str]:
        if not self.rec_dir.is_dir():
            return []
        files = sorted(self.rec_dir.rglob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True)
        return [str(p.relative_to(self.rec_dir)) for p in files[:200]]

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
        clients = self._clients
        if op == "hello":
            clients[cid] = arg
            self.tuning.build(arg["client"], order=100)
            if self.rec_state is not None:
                arg["rec_msg"].content = self._recorder_text(self.rec_state)
            return
        if op == "gone":
            clients.pop(cid, None)
            self.roles.forget(cid)
            self.tuning.forget(cid)
            return
        c = clients.get(cid)
        clinician = self.roles.is_clinician(cid)   # THE check: on the server, per browser
        if op == "view3d" and c is not None:        # this browser only; anyone may (it steers nothing)
            c["view_css"].content = "" if arg else HIDE_SCENE_CSS
        elif op == "login" and c is not None:
            ok, why = self.roles.login(cid, arg or "")
            c["code"].value = ""
            c["role"].content = "role: **clinician** (may steer)" if ok else f"role: **viewer** — {html.escape(why)}"
            c["unlock"].visible, c["lock"].visible, c["code"].visible = not ok, ok, not ok
        elif op == "logout" and c is not None:
            self.roles.logout(cid)
            c["role"].content = "role: **viewer** (watch only)"
            c["unlock"].visible, c["lock"].visible, c["code"].visible = True, False, True
        elif op == "rec":
            cmd, sess, notes = arg
            if not clinician or self.secret is None:
                if c is not None:
                    c["rec_msg"].content = ("refused — the clinician passcode is needed to record" if not clinician
                                            else "refused — this dashboard has no lab secret")
                return
            self._publisher(control_key(self.rig)).put(
                msgspec.json.encode(make_control(cmd, sess, notes, self.secret, str(cid))))
            if c is not None:
                c["rec_msg"].content = f"{cmd} sent to the recorder…"
        elif op == "rig":
            if not clinician:
                self.rig_select.value = self.rig
                return
            if arg != self.rig:
                self._switch_rig(arg)
        elif op == "rp_refresh":
            self.rp_file.options = self._recordings() or ["(none)"]
        elif op == "rp_open":
            if not clinician:
                self.rp_msg.content = "opening a recording needs the clinician role"
                return
            self._open_replay(arg)
        elif op == "rp_seek":
            if self.replay is None:
                return
            if not clinician:
                self.rp_slider.value = self._replay_t
                return
            self._seek(float(arg))
        elif op == "rp_live":
            if not clinician:
                return
            self.replay, self.replay_view = None, None
            self.rp_slider.disabled = True
            self.rp_msg.content = "live"
            self.scene._version = self.panels._version = -1

    def _switch_rig(self, rig: str) -> None:
        self.log.info("switching to rig %s", rig)
        self._unsubscribe()
        self.rig = rig
        self.view = LabView(rig)
        self.latest = {n: _Latest() for n in POSE}
        self.fed_seq = {n: 0 for n in POSE}
        self.q = queue.SimpleQueue()
        self.tuning.reset()
        self.rec_state = None
        self.scene._version = self.panels._version = -1
        self._subscribe(rig)

    def _open_replay(self, rel: str) -> None:
        base = self.rec_dir.resolve()
        path = (base / rel).resolve()
        if base not in path.parents or not path.is_file():
            self.rp_msg.content = f"not a recording in {self.rec_dir}: {html.escape(rel)}"
            return
        try:
            rp = Replay(path, pose_hz=float(self.cfg["dashboard.history_hz"]))
        except Exception as e:  # noqa: BLE001 - a bad file is a message, not a crash
            self.rp_msg.content = f"cannot open {html.escape(rel)}: {e}"
            return
        self.replay = rp
        self.rp_slider.min, self.rp_slider.max = rp.t0, rp.t1
        self.rp_slider.disabled = False
        self.rp_msg.content = f"replaying **{html.escape(rel)}** (rig {rp.rig}, {rp.t1 - rp.t0:.1f} s)"
        self._seek(rp.t0 + min(1.0, rp.t1 - rp.t0))

    def _seek(self, t: float) -> None:
        assert self.replay is not None
        self._replay_t = t
        if self.rp_slider.value != t:
            self.rp_slider.value = t
        self.replay_view = self.replay.view_at(t)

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
                self.header.content = self._header_html(shown)
            if now >= self._next["status"]:
                self._next["status"] = now + 1.0 / float(self.cfg["dashboard.status_hz"])
                self._rate_tick(now)
                self.status_html.content = self._status_html(shown)
        if changed:
            self.server.flush()      # send this window now rather than after viser's 1/60 s windowing pause
        if now >= self._next["query"]:
            self._next["query"] = now + 2.0
            missing = [s for s, h in self.view.services.items() if h.alive and s not in self.tuning.known_services
                       and s in self.tuning.groups]
            if missing or not self.tuning.known_services:
                self._query_params(self.rig)

    def _rate_tick(self, now: float) -> None:
        dt = now - self._rate_t
        if dt >= 1.0:
            n = self.latest["estimate/leg"].seq
            self.est_rate = (n - self._rate_n) / dt
            self._rate_n, self._rate_t = n, now

    # ================================================================== text
    def _header_html(self, v: LabView | None = None) -> str:
        v = v or getattr(self, "view", None)
        e = v.estimate if v is not None else None
        mode = "replay" if getattr(self, "replay_view", None) is not None else "live"
        t = e.t if e is not None else math.nan
        recv = v.estimate_wall if v is not None else math.nan
        sw = v.current if v is not None else None
        swing_s = t - sw.t0 if sw is not None and sw.t_end is None and v.phase == "swing" else math.nan
        return (f"<div style='font-size:0.9em'><b>SwingSafe</b> · rig <b>{html.escape(self.rig)}</b> · {mode} · "
                f"estimate t = <span id='ss-est' data-t='{t:.6f}' data-recv='{recv:.6f}' "
                f"data-sent='{time.time():.6f}' data-swing-s='{swing_s:.3f}'>{t:.3f}</span> s</div>")

    def _status_html(self, v: LabView) -> str:
        wall = time.time()
        e = v.estimate
        cur = v.current
        ctrl = cur.controller if cur is not None else (v.truth.controller if v.truth else "-")
        rows = [f"<div style='font-size:0.85em;line-height:1.35'>"
                f"<b>gait</b> phase <b id='ss-phase'>{v.phase}</b> · swing <b id='ss-swing'>{v.swing_count}</b>"
                f" · controller <b>{html.escape(str(ctrl))}</b>"]
        trips = v.trip_table()
        if trips:
            rows.append("<br><b>trips</b> " + " · ".join(
                f"{html.escape(c)}: {k}/{n} ({(r * 100 if r == r else 0):.0f}%)" for c, n, k, r in trips))
        ps = v.planner_stats()
        rows.append(f"<br><b>planner</b> cycle p50 {ps['solve_ms_p50']:.2f} ms, max {ps['solve_ms_max']:.2f} ms · "
                    f"QP <b>{html.escape(ps['status'])}</b> · QP failures {ps['qp_failures']} · "
                    f"fallbacks {ps['fallbacks']}" + (f" · mode {html.escape(ps['mode'])}" if ps["mode"] else ""))
        est = v.services.get("estimation")
        ekf = ""
        if est is not None and est.status is not None:
            rej = {k.removeprefix("ekf.").removesuffix("_rejected").removesuffix("_rejections"): val
                   for k, val in est.status.counters.items() if "reject" in k}
            ekf = " · rejections " + (", ".join(f"{html.escape(k)} {val:.0f}" for k, val in sorted(rej.items())) or "0")
        rows.append(f"<br><b>EKF</b> <span id='ss-ekf-rate'>{self.est_rate:.0f}</span> Hz (estimates received)" + ekf +
                    (" · LIDAR used" if e is not None and e.lidar_used else ""))
        rs = self.rec_state
        if rs is not None:
            age = wall - self.rec_state_wall
            if rs.error:
                rec = f"<span style='color:#d00000'><b>recorder error: {html.escape(rs.error)}</b></span>"
            elif rs.recording:
                rec = (f"<span style='color:#d00000'>● recording</span> <b>{html.escape(rs.session)}</b> "
                       f"{rs.messages} msgs, {rs.bytes / 1e6:.1f} MB → {html.escape(rs.path)}")
            else:
                rec = "not recording" + (f" (last: {html.escape(rs.path)})" if rs.path else "")
            if not rs.last_ok and rs.last_reason:
                rec += f" · last command refused: {html.escape(rs.last_reason)}"
            if age > 3.0:
                rec += " · <span style='color:#d00000'>recorder silent</span>"
            rows.append(f"<br><b>recording</b> <span id='ss-rec'>{rec}</span>")
        rows.append(f"<table id='ss-health' data-at='{wall:.3f}' style='border-collapse:collapse;margin-top:4px;"
                    "width:100%;font-size:0.92em;line-height:1.3'>"
                    "<style>#ss-health td, #ss-health th {padding: 0 0.2em}</style>"
                    "<tr style='white-space:nowrap'><th align=left>service</th><th>alive</th><th>heartbeat</th>"
                    "<th align=right>rate</th><th align=right>late p99</th><th align=left>&nbsp;state</th></tr>")
        health = v.health(wall, self.stale_after)
        names = list(EXPECTED) + [n for n in health if n not in EXPECTED]
        for name in names:
            h = health.get(name)
            if h is None:
                level, cells = "unseen", ("–", "–", "–", "–", "not seen")
            else:
                level = h["level"]
                svc = v.services[name]
                late = h["lateness_ms"]
                cells = ("yes" if svc.alive else "no",
                         f"{h['age_s']:.1f} s" if math.isfinite(h["age_s"]) else "–",
                         f"{h['rate_hz']:.0f} Hz" if h["rate_hz"] == h["rate_hz"] else "–",
                         (f"{late:.1f} ms" if late < 100 else f"{late / 1e3:.1f} s") if late == late else "–",
                         html.escape(h["why"] or h["state"]))
            col = LEVEL_COLOR[level]
            prev = self._levels.get(name)
            if prev is None or prev[0] != level:
                self._levels[name] = prev = (level, wall)
            rows.append(f"<tr data-service='{html.escape(name)}' data-level='{level}' data-since='{prev[1]:.3f}' "
                        f"style='color:{col};vertical-align:top'>"
                        f"<td style='white-space:nowrap'><b>{'●' if level != 'unseen' else '○'} {html.escape(name)}</b></td>"
                        + "".join(f"<td align={a} style='white-space:nowrap'>{x}</td>"
                                  for a, x in zip(("center", "center", "right", "right"), cells[:-1]))
                        + f"<td>&nbsp;{cells[-1]}</td></tr>")
        rows.append("</table></div>")
        return "".join(rows)

    # ================================================================== runtime hooks
    def counters(self) -> dict[str, float]:
        return {"port": float(self.port), "clients": float(len(self.server.get_clients())),
                "clinicians": float(self.roles.clinicians), "scene_updates": float(self.scene.updates),
                "panel_updates": float(self.panels.updates), "estimate_rx": float(self.latest["estimate/leg"].seq),
                "param_requests": float(self.tuning.sent), "refused_not_clinician": float(self.tuning.refused_locally),
                "queue": float(self.q.qsize())}

    def close(self) -> None:
        self._unsubscribe()
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        server = getattr(self, "server", None)
        if server is not None:
            server.stop()
