"""Each browser's controls and what the server does with them: 3-D view, recording, rig, replay.

Every input is *per browser* (``client.gui``): a viewer's browser holds no widget another browser
sees, so a forged websocket message can change nothing but that viewer's own widgets (a
server-wide widget's value is changed and re-broadcast by viser before any callback could
refuse it).  GUI callbacks only queue; :meth:`Controls.handle` runs on the node's thread and asks
:class:`web.auth.Roles` for the sender's role before it does anything that steers: start/stop a
recording, switch the rig, open or scrub a replay.  A refused action is audited with its reason.
"""
from __future__ import annotations

import html

import msgspec

from web.recording import Replay, control_key
from web.render import HIDE_SCENE_CSS, recorder_text

VIEW_HINT = ("off: this browser stops drawing the 3-D scene (a machine without graphics acceleration, or one "
             "that also runs the rig); panels and status stay live")


class Controls:
    def __init__(self, node):
        self.node = node
        self.clients: dict[int, dict] = {}
        self._rec_text = None

    # ------------------------------------------------------------------ per browser
    def build(self, client, login) -> dict:
        n = self.node
        gui, cid, q = client.gui, client.client_id, n.inbox.put
        c = {"client": client}
        view3d = gui.add_checkbox("3-D view", True, order=0.6, hint=VIEW_HINT)
        c["view_css"] = gui.add_html("", order=0.61)
        view3d.on_update(lambda e: e.client and q(("view3d", cid, bool(e.target.value))))
        c["rig"] = gui.add_dropdown("rig", n.rigs, initial_value=n.rig, order=0.5,
                                    hint="which rig to watch (clinician only)")
        c["rig"].on_update(lambda e: e.client and q(("rig", cid, e.target.value)))
        c.update(login.build(gui, cid))
        # An Open Source Leg's emergency stop (osl.estop, owned by its acquisition service): the same
        # signed, clinician-only, audited path as every parameter, one click away.
        with gui.add_folder("Leg emergency stop", order=0.45, expand_by_default=True):
            estop = gui.add_button("EMERGENCY STOP (leg)", color="red",
                                   hint="both joints of the Open Source Leg to the safe impedance (clinician)")
            release = gui.add_button("Release e-stop (the leg homes again)")
            c["estop_msg"] = gui.add_markdown("")
        estop.on_click(lambda e: q(("estop", cid, True)))
        release.on_click(lambda e: q(("estop", cid, False)))
        with gui.add_folder("Recording", order=40, expand_by_default=False):
            sess = gui.add_text("session name", "session")
            notes = gui.add_text("notes", "", multiline=True)
            start = gui.add_button("Start recording", color="red")
            stop = gui.add_button("Stop recording")
            c["rec_msg"] = gui.add_markdown("")
        start.on_click(lambda e: q(("rec", cid, ("start", sess.value, notes.value))))
        stop.on_click(lambda e: q(("rec", cid, ("stop", "", ""))))
        with gui.add_folder("Replay a recording", order=60, expand_by_default=False):
            c["rp_file"] = gui.add_dropdown("recording", self.recordings() or ["(none)"])
            refresh = gui.add_button("Refresh list")
            open_ = gui.add_button("Open (clinician)")
            rp = n.replay
            c["rp_slider"] = gui.add_slider("rig time (s)", rp.t0 if rp else 0.0, rp.t1 if rp else 1.0, 0.01,
                                            n._replay_t if rp else 0.0, disabled=rp is None)
            live = gui.add_button("Back to live")
            c["rp_msg"] = gui.add_markdown("")
        with gui.add_folder("Sessions", order=55, expand_by_default=True):
            c["ss_html"] = gui.add_html(n.sessions.table_html(False))
            c["ss_file"] = gui.add_dropdown("session", n.sessions.files(), visible=False,
                                            hint="a recording of the folder (clinician)")
            c["ss_report"] = gui.add_button("Make report", visible=False,
                                            hint="analyze's HTML report, made in the background (clinician)")
            c["ss_replay"] = gui.add_button("Replay", visible=False, hint="open it in the replay (clinician)")
            c["ss_msg"] = gui.add_markdown("")
        c["ss_report"].on_click(lambda e: q(("ss_report", cid, c["ss_file"].value)))
        c["ss_replay"].on_click(lambda e: q(("ss_replay", cid, c["ss_file"].value)))
        refresh.on_click(lambda e: q(("rp_refresh", cid, None)))
        open_.on_click(lambda e: q(("rp_open", cid, c["rp_file"].value)))
        c["rp_slider"].on_update(lambda e: e.client and q(("rp_seek", cid, e.target.value)))
        live.on_click(lambda e: q(("rp_live", cid, None)))
        return c

    def recordings(self) -> list[str]:
        d = self.node.rec_dir
        if not d.is_dir():
            return []
        files = sorted(d.rglob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True)
        return [str(p.relative_to(d)) for p in files[:200]]

    def everyone(self, key: str, **props) -> None:
        for c in self.clients.values():
            for k, v in props.items():
                setattr(c[key], k, v)

    def show_recorder(self, rs) -> None:
        txt = recorder_text(rs)
        if txt != self._rec_text:
            self._rec_text = txt
            self.everyone("rec_msg", content=txt)

    # ------------------------------------------------------------------ node thread
    def refuse(self, cid: int, what: str, why: str) -> None:
        n = self.node
        n.audit.record(what, ok=False, reason=why, actor=n.roles.name_of(cid), role=n.roles.role_of(cid),
                       address=n.addresses.get(cid, ""))

    def handle(self, op: str, cid: int, arg) -> None:
        n = self.node
        c = self.clients.get(cid)
        clinician = n.roles.is_clinician(cid)      # THE check: on the server, per browser
        if clinician and op != "view3d":
            n.roles.touch(cid)
        if op == "view3d" and c is not None:        # this browser only; anyone may (it steers nothing)
            c["view_css"].content = "" if arg else HIDE_SCENE_CSS
        elif op == "rec":
            cmd, sess, notes = arg
            if not clinician or n.secret is None:
                why = "the clinician role is needed to record" if not clinician else "this dashboard has no lab secret"
                self.refuse(cid, f"record_{cmd}", why)
                if c is not None:
                    c["rec_msg"].content = ("refused — the clinician passcode is needed to record" if not clinician
                                            else "refused — this dashboard has no lab secret")
                return
            req = n.signer.request("recorder.control", {"cmd": cmd, "session": sess, "notes": notes}, n.rig,
                                   session=n.session_of(cid), target="recorder")
            n._publisher(control_key(n.rig)).put(msgspec.json.encode(req))
            if c is not None:
                c["rec_msg"].content = f"{cmd} sent to the recorder…"
        elif op == "estop":
            what = "estop" if arg else "estop_release"
            if not clinician or n.secret is None:
                why = "the clinician role is needed to stop the leg" if not clinician else "this dashboard has no lab secret"
                self.refuse(cid, what, why)
                if c is not None:
                    c["estop_msg"].content = f"refused — {why}"
                return
            out = n.tuning.request(cid, "osl.estop", bool(arg))
            n.audit.record(what, ok=out in ("sent", "unchanged"), reason=f"osl.estop = {bool(arg)}: {out}",
                           actor=n.roles.name_of(cid), role=n.roles.role_of(cid), address=n.addresses.get(cid, ""),
                           key="osl.estop", new=bool(arg))
            if c is not None:
                c["estop_msg"].content = f"osl.estop = {bool(arg)}: {out}"
        elif op == "rig":
            if not clinician:
                if c is not None:
                    c["rig"].value = n.rig
                if arg != n.rig:
                    self.refuse(cid, "rig_switch", f"the clinician role is needed to switch to rig {arg!r}")
                return
            if arg != n.rig and arg in n.rigs:
                n.audit.record("rig_switch", actor=n.roles.name_of(cid), role=n.roles.role_of(cid),
                               address=n.addresses.get(cid, ""), old=n.rig, new=arg, reason="rig switched")
                n.switch_rig(arg)
                self.everyone("rig", value=arg)
        elif op in ("ss_report", "ss_replay"):
            if not clinician:
                self.refuse(cid, "session_report" if op == "ss_report" else "session_replay",
                            "the clinician role is needed for a session's report or replay")
                if c is not None:
                    c["ss_msg"].content = "refused — the clinician role is needed"
                return
            rec = n.sessions.resolve(str(arg))
            if rec is None:
                if c is not None:
                    c["ss_msg"].content = f"not a recording of {html.escape(str(n.rec_dir))}: {html.escape(str(arg))}"
                return
            if op == "ss_report":
                msg = n.sessions.request_report(rec, cid)
                n._next["sessions"] = 0.0
            else:
                self.open_replay(str(arg))
                msg = f"replay: {html.escape(str(arg))}"
            if c is not None:
                c["ss_msg"].content = html.escape(msg)
        elif op == "rp_refresh" and c is not None:
            c["rp_file"].options = self.recordings() or ["(none)"]
        elif op == "rp_open":
            if not clinician:
                if c is not None:
                    c["rp_msg"].content = "opening a recording needs the clinician role"
                return
            self.open_replay(str(arg))
        elif op == "rp_seek":
            if n.replay is None:
                return
            if not clinician:
                if c is not None:
                    c["rp_slider"].value = n._replay_t
                return
            self.seek(float(arg))
        elif op == "rp_live":
            if not clinician:
                return
            n.replay, n.replay_view = None, None
            self.everyone("rp_slider", disabled=True)
            self.everyone("rp_msg", content="live")
            n.redraw()

    def open_replay(self, rel: str) -> None:
        n = self.node
        base = n.rec_dir.resolve()
        path = (base / rel).resolve()
        if base not in path.parents or not path.is_file():
            self.everyone("rp_msg", content=f"not a recording in {html.escape(str(n.rec_dir))}: {html.escape(rel)}")
            return
        try:
            rp = Replay(path, pose_hz=float(n.cfg["dashboard.history_hz"]))
        except Exception as e:  # noqa: BLE001 - a bad file is a message, not a crash
            self.everyone("rp_msg", content=f"cannot open {html.escape(rel)}: {html.escape(str(e))}")
            return
        n.replay = rp
        self.everyone("rp_slider", min=rp.t0, max=rp.t1, disabled=False)
        self.everyone("rp_msg", content=f"replaying **{html.escape(rel)}** (rig {rp.rig}, {rp.t1 - rp.t0:.1f} s)")
        self.seek(rp.t0 + min(1.0, rp.t1 - rp.t0))

    def seek(self, t: float) -> None:
        n = self.node
        n._replay_t = t
        for c in self.clients.values():
            if c["rp_slider"].value != t:
                c["rp_slider"].value = t
        n.replay_view = n.replay.view_at(t)

