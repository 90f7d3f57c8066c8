"""Live tuning: every tunable key, grouped by owning service, per browser.

A change typed by a browser is checked on the server: only a client that holds the clinician
role (:class:`web.auth.Roles`) gets its change signed (:func:`services.common.auth.make_request`,
session = the viser client id) and published on ``params/{service}/set``.  The widgets then show
the value *in force*, from the service's ``params/{service}`` ParamState, never the typed value;
a refused change shows the service's reason and the widget goes back to the value in force.

The GUI callbacks run on viser's threads; they only queue.  :meth:`Tuning.process` (the node's
thread) does the checks, the publishing and the widget updates.

Two rules keep a clinician's typing intact:

* numbers are typed into plain text fields and parsed here (``float``/``int``; anything else
  goes to the service as typed, which refuses it with its reason).  viser's number field
  (Mantine NumberInput on react-number-format) keeps the caret of the last key that changed
  nothing (Enter, Tab); after the server set the field (a refusal putting back the value in
  force) the next edit without its own keydown (a paste from the menu, a drop, autofill,
  Playwright's ``fill``) was measured against that stale caret and silently reverted, so it
  was never sent;
* the value in force is never written into a field its browser is still editing (a typed
  value waiting out the debounce): only the "in force" line under it changes, and the field
  follows once that browser's last change has been answered.
"""
from __future__ import annotations

import html
import math
import queue
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Callable

from schemas.messages import ParamState
from services.common import auth as lab_auth
from services.common.config import Param, registry

ACK_TIMEOUT_S = 5.0
DEBOUNCE_S = 0.4      # a value must rest this long in the field before it is sent (typing "0.025" sends once)


def tunable_groups(reg: dict[str, Param] | None = None) -> dict[str, list[Param]]:
    """Tunable params by owning service, sorted."""
    groups: dict[str, list[Param]] = defaultdict(list)
    for p in (reg or registry()).values():
        if p.tunable:
            groups[p.owner].append(p)
    return {s: sorted(ps, key=lambda p: p.key) for s, ps in sorted(groups.items())}


def fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, bool):
        return "on" if v else "off"
    return str(v)


def _md(text: Any) -> str:
    """Text from a browser or a service, put into markdown that viser renders with raw HTML: escaped."""
    return html.escape(str(text), quote=False)


def describe(p: Param) -> str:
    return f"{p.doc}; {p.allowed()}" + (f" [{p.unit}]" if p.unit else "")


@dataclass
class _ClientWidgets:
    inputs: dict[str, Any] = field(default_factory=dict)
    infos: dict[str, Any] = field(default_factory=dict)
    result: Any = None


@dataclass
class _Pending:
    client_id: int
    key: str
    value: Any
    sent: float
    timed_out: bool = False


class Tuning:
    def __init__(self, roles, publish: Callable[[str, Any], None], secret: bytes | None,
                 clock=time.monotonic, sign: Callable[..., Any] | None = None,
                 audit: Callable[[int, str, Any, str], None] | None = None):
        self.roles = roles
        self.publish = publish            # publish(service, ParamSet)
        self.secret = secret
        # sign(key, value, client_id, target) -> ParamSet (the dashboard's Signer: rig, sender, counter)
        self.sign = sign or (lambda key, value, cid, target: lab_auth.make_request(
            key, value, secret, session=str(cid), target=target))
        self.audit = audit or (lambda cid, key, value, why: None)    # a change refused here, before signing
        self.clock = clock
        self.groups = tunable_groups()
        self.params = {p.key: p for ps in self.groups.values() for p in ps}
        self.in_force: dict[str, Any] = {}
        self.known_services: set[str] = set()
        self.note: dict[str, str] = {}          # key → last result, shown to everyone
        self.pending: dict[str, _Pending] = {}
        self.clients: dict[int, _ClientWidgets] = {}
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.typed: dict[tuple[int, str], tuple[Any, float]] = {}
        self.sent = 0
        self.refused_locally = 0

    # ------------------------------------------------------------------ GUI (per client)
    def build(self, client, order: float = 100.0) -> None:
        gui = client.gui
        cw = _ClientWidgets()
        self.clients[client.client_id] = cw
        with gui.add_folder("Live tuning", order=order, expand_by_default=False):
            cw.result = gui.add_markdown("Changes need the clinician role.")
            for service, params in self.groups.items():
                with gui.add_folder(f"{service} ({len(params)})", expand_by_default=False):
                    for p in params:
                        h = self._widget(gui, p)
                        cw.inputs[p.key] = h
                        cw.infos[p.key] = gui.add_markdown(self._info(p))
                        h.on_update(self._callback(p.key))

    def _widget(self, gui, p: Param):
        label = p.key.split(".", 1)[1] + (f" ({p.unit})" if p.unit else "")
        v = self.in_force.get(p.key, p.default)
        hint = describe(p)
        if p.kind is bool:
            return gui.add_checkbox(label, bool(v), hint=hint)
        if p.choices is not None:
            return gui.add_dropdown(label, [str(c) for c in p.choices], initial_value=str(v), hint=hint)
        return gui.add_text(label, self._text(p, v), hint=hint)   # numbers too: see the module docstring

    @staticmethod
    def _text(p: Param, v: Any) -> str:
        """How a value reads in its field (the same as on the "in force" line)."""
        if p.kind is list:
            return ", ".join(fmt(x) for x in v)
        if p.kind in (int, float) and not isinstance(v, bool):
            return fmt(v)
        return str(v)

    def _callback(self, key: str):
        def cb(event) -> None:
            if event.client is None:      # our own assignment of the value in force
                return
            self.inbox.put(("set", event.client.client_id, key, event.target.value))
        return cb

    def forget(self, client_id: int) -> None:
        self.inbox.put(("forget", client_id, "", None))

    # ------------------------------------------------------------------ node thread
    def process(self) -> None:
        while True:
            try:
                op, cid, key, value = self.inbox.get_nowait()
            except queue.Empty:
                break
            if op == "forget":
                self.clients.pop(cid, None)
                for k in [k for k in self.typed if k[0] == cid]:
                    del self.typed[k]
            elif op == "set":
                self.typed[(cid, key)] = (value, self.clock())
        now = self.clock()
        for (cid, key), (value, when) in list(self.typed.items()):
            if now - when >= DEBOUNCE_S:
                del self.typed[(cid, key)]
                self.request(cid, key, value)
        for rid, pnd in list(self.pending.items()):
            if now - pnd.sent > 60.0:
                del self.pending[rid]
                continue
            if now - pnd.sent > ACK_TIMEOUT_S and not pnd.timed_out:
                pnd.timed_out = True          # kept: a late answer is still shown to its browser
                svc = self.params[pnd.key].owner
                self._tell(pnd.client_id, f"**{pnd.key}**: no answer from {svc} (not running?); nothing changed")
                self.note[pnd.key] = f"no answer from {svc}"
                self._show(pnd.key)

    def request(self, client_id: int, key: str, typed: Any) -> str:
        """One change from one browser: checked here, on the server. Returns what happened."""
        p = self.params.get(key)
        if p is None:
            return "unknown key"
        if not self.roles.is_clinician(client_id):
            self.refused_locally += 1
            self.audit(client_id, key, typed, "the clinician role is needed to change parameters")
            self._tell(client_id, f"**{key}**: refused — the clinician passcode is needed to change parameters")
            self._show(key, only=client_id)
            return "refused: not clinician"
        if self.secret is None:
            self._tell(client_id, f"**{key}**: refused — this dashboard has no lab secret")
            self._show(key, only=client_id)
            return "refused: no secret"
        value = self._parse(p, typed)
        if key in self.in_force and self.in_force[key] == value:
            self._tell(client_id, f"**{key}** = {_md(fmt(value))} is already in force")
            self._show(key, only=client_id)
            return "unchanged"
        req = self.sign(key, value, client_id, p.owner)
        self.pending[req.request_id] = _Pending(client_id, key, value, self.clock())
        self.publish(p.owner, req)
        self.sent += 1
        self._tell(client_id, f"**{key}** = {_md(fmt(value))}: sent to {p.owner}, waiting for its answer…")
        return "sent"

    @staticmethod
    def _parse(p: Param, typed: Any) -> Any:
        if p.choices is not None:
            for c in p.choices:
                if str(c) == typed:
                    return c
            return typed
        if p.kind is list and isinstance(typed, str):
            return "[" + typed + "]"   # the service parses and validates it like --set
        if p.kind in (int, float) and isinstance(typed, str):
            text = typed.strip()
            try:
                v = int(text) if p.kind is int else float(text)
            except ValueError:
                return text            # the service refuses it and says why
            return v if math.isfinite(v) else text
        return typed

    def on_state(self, st: ParamState) -> None:
        """``params/{service}``: the values in force, and the answer to a request."""
        self.known_services.add(st.service)
        changed = [k for k, v in st.values.items() if self.in_force.get(k, object()) != v]
        self.in_force.update(st.values)
        ack = st.ack
        if ack is not None:
            pnd = self.pending.pop(ack.request_id, None)
            if ack.ok:
                self.note[ack.key] = f"applied by {st.service}"
            else:
                self.note[ack.key] = f"refused by {st.service}: {_md(ack.reason)}"
            if pnd is not None:
                self._tell(pnd.client_id, f"**{ack.key}**: " + (
                    f"applied by {st.service}, in force {_md(fmt(ack.value))}" if ack.ok
                    else f"refused by {st.service}: {_md(ack.reason)}"))
            if ack.key not in changed:
                changed.append(ack.key)
        for k in changed:
            if k in self.params:
                self._show(k)

    def reset(self) -> None:
        """Rig switch: nothing is known in force any more."""
        self.in_force.clear()
        self.known_services.clear()
        self.note.clear()
        self.pending.clear()
        for k in self.params:
            self._show(k)

    # ------------------------------------------------------------------ display
    def _info(self, p: Param) -> str:
        v = self.in_force.get(p.key)
        s = f"in force: **{fmt(v)}** {p.unit}" if p.key in self.in_force else "in force: unknown (no answer yet)"
        s += f" · {p.allowed()}"
        if p.key in self.note:
            s += f" · _{self.note[p.key]}_"
        return s

    def _show(self, key: str, only: int | None = None) -> None:
        p = self.params[key]
        info = self._info(p)
        for cid, cw in list(self.clients.items()):
            if only is not None and cid != only:
                continue
            h = cw.inputs.get(key)
            if h is None:
                continue
            editing = (cid, key) in self.typed        # that browser is still typing: leave its field alone
            if (key in self.in_force or only is not None) and not editing:
                v = self.in_force.get(key, p.default)
                v = str(v) if p.choices is not None else (bool(v) if p.kind is bool else self._text(p, v))
                try:
                    h.value = v          # fires our callback with client=None: ignored
                except Exception:  # noqa: BLE001 - a GUI type mismatch must not kill the dashboard
                    pass
            cw.infos[key].content = info

    def _tell(self, client_id: int, text: str) -> None:
        cw = self.clients.get(client_id)
        if cw is not None and cw.result is not None:
            cw.result.content = text
