"""The Sessions panel: the recordings folder, newest first, each session's report one click away (issue 25).

* **The list** (everyone): date, session name, notes, duration, size, swings / trips per controller,
  from each recording's summary (``services/recorder/sessions.py``: the sidecar the recorder writes
  when a recording ends; never the recording itself), refreshed every ``dashboard.sessions_refresh_s``
  and when a recording ends.  A viewer sees the list only.
* **Clinicians** (checked on the server, per browser, as every steering action: :class:`web.auth.Roles`)
  also get, per row, a report link and a download link, and pick a session for **Make report** (the
  ``analyze`` HTML report, made by :mod:`web.report_job` in a process of its own at low priority,
  one at a time, its stage and percentage shown in the row) and **Replay** (the replay that exists,
  :meth:`web.controls.Controls.open_replay`).
* **Serving**: the links are ``/swingsafe/report/<token>/<file>`` and ``/swingsafe/download/<token>/<file>``
  on the dashboard's own port, answered in the handshake hook (:class:`web.origin.HandshakeGuard`
  ``route``) before viser sees the request.  The token is minted per browser when it is a clinician's
  and is honoured only while that browser still holds the clinician role (logout, idle timeout and
  revocation end it); the file must be a recording of the folder.  Every report made and file served
  is audited (``session_report``, ``session_download``).
"""
from __future__ import annotations

import html
import http
import json
import secrets
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote, unquote

from services.recorder import sessions as S

ROOT = Path(__file__).resolve().parents[1]
REPORT = ".report.html"
PROGRESS = ".report.json"
PREFIX = "/swingsafe/"


def report_path(rec: Path) -> Path:
    return Path(str(rec) + REPORT)


def progress_path(rec: Path) -> Path:
    return Path(str(rec) + PROGRESS)


class Sessions:
    def __init__(self, node):
        self.node = node
        self.rows: list[dict] = []
        self.listed_at = -1e9
        self.tokens: dict[str, int] = {}        # token → viser client id
        self.by_client: dict[int, str] = {}
        self.job: tuple[subprocess.Popen, Path, int] | None = None
        self.queue: list[tuple[Path, int]] = []
        self.list_ms = 0.0
        self.served = 0
        self._html: dict[int, str] = {}

    # ------------------------------------------------------------------ list
    @property
    def folder(self) -> Path:
        return self.node.rec_dir

    def refresh(self, force: bool = False) -> bool:
        now = time.monotonic()
        if not force and now - self.listed_at < float(self.node.cfg["dashboard.sessions_refresh_s"]):
            return False
        t0 = time.perf_counter()
        self.rows = S.list_sessions(self.folder, limit=int(self.node.cfg["dashboard.sessions_max"]))
        self.list_ms = (time.perf_counter() - t0) * 1e3
        self.listed_at = now
        return True

    def files(self) -> list[str]:
        return [r["file"] for r in self.rows] or ["(none)"]

    def resolve(self, rel: str) -> Path | None:
        """A recording of the folder named by ``rel`` (no escape from it), else None."""
        base = self.folder.resolve()
        try:
            p = (base / rel).resolve()
        except (OSError, ValueError):
            return None
        if base not in p.parents or not p.is_file() or not p.name.endswith(".mcap"):
            return None
        return p

    # ------------------------------------------------------------------ tokens (node thread mints, HTTP thread reads)
    def token_for(self, cid: int) -> str:
        tok = self.by_client.get(cid)
        if tok is None:
            tok = secrets.token_urlsafe(18)
            self.by_client[cid] = tok
            self.tokens[tok] = cid
        return tok

    def forget(self, cid: int) -> None:
        tok = self.by_client.pop(cid, None)
        if tok is not None:
            self.tokens.pop(tok, None)
        self._html.pop(cid, None)

    # ------------------------------------------------------------------ rendering
    def report_state(self, rec: Path) -> tuple[str, str]:
        """(``none`` | ``queued`` | ``running`` | ``ready`` | ``failed``, what to say)."""
        if self.job is not None and self.job[1] == rec:
            try:
                pr = json.loads(progress_path(rec).read_text())
                return "running", f"{pr.get('stage', '')} {100 * float(pr.get('frac', 0)):.0f}%"
            except (OSError, ValueError):
                return "running", "starting 0%"
        if any(q[0] == rec for q in self.queue):
            return "queued", "queued"
        rp = report_path(rec)
        try:
            if rp.stat().st_mtime >= rec.stat().st_mtime:
                return "ready", "ready"
        except OSError:
            pass
        try:
            pr = json.loads(progress_path(rec).read_text())
            if pr.get("error"):
                return "failed", "failed: " + str(pr["error"])
        except (OSError, ValueError):
            pass
        return "none", ""

    def table_html(self, clinician: bool, token: str = "") -> str:
        esc = html.escape
        head = ["date (UTC)", "session", "notes", "duration", "size", "swings / trips"]
        if clinician:
            head += ["report", "file"]
        out = [f"<div id='ss-sessions' data-rows='{len(self.rows)}' data-clinician='{int(clinician)}' "
               "style='max-height:22em;overflow:auto;font-size:0.8em'>",
               "<table style='border-collapse:collapse;width:100%'><tr>"
               + "".join(f"<th style='text-align:left;padding:1px 4px'>{h}</th>" for h in head) + "</tr>"]
        for r in self.rows:
            f = r["file"]
            cut = r.get("cut") or ""
            date = (r.get("started_utc") or "")[:16].replace("T", " ")
            cells = [esc(date), esc(str(r.get("session", ""))) + (f" <i style='color:#b00'>({esc(cut)})</i>" if cut else ""),
                     esc(str(r.get("notes", ""))), S.fmt_duration(r.get("duration_s")), S.fmt_bytes(r.get("bytes")),
                     esc(S.counts_text(r))]
            state = ""
            if clinician:
                rec = self.folder / f
                state, say = self.report_state(rec)
                url = quote(f, safe="/")
                rep = (f"<a href='{PREFIX}report/{token}/{url}' target='_blank' class='ss-report'>open report</a>"
                       if state == "ready" else esc(say))
                cells += [rep, f"<a href='{PREFIX}download/{token}/{url}' class='ss-download' download>download</a>"]
            out.append(f"<tr data-file='{esc(f)}' data-report='{state}'>"
                       + "".join(f"<td style='padding:1px 4px;border-top:1px solid #ddd'>{c}</td>" for c in cells)
                       + "</tr>")
        if not self.rows:
            out.append(f"<tr><td colspan='{len(head)}'>no recordings in {esc(str(self.folder))}</td></tr>")
        out.append("</table></div>")
        return "".join(out)

    def show(self, clients: dict, is_clinician) -> None:
        """Each browser's list (links only in a clinician's) and its clinician controls' visibility."""
        for cid, c in clients.items():
            if "ss_html" not in c:
                continue
            clin = bool(is_clinician(cid))
            if not clin:                  # a browser that lost the role loses its links' token
                tok = self.by_client.pop(cid, None)
                if tok is not None:
                    self.tokens.pop(tok, None)
            txt = self.table_html(clin, self.token_for(cid) if clin else "")
            if self._html.get(cid) != txt:
                self._html[cid] = txt
                c["ss_html"].content = txt
            for k in ("ss_file", "ss_report", "ss_replay"):
                if c[k].visible != clin:
                    c[k].visible = clin
            opts = tuple(self.files())
            if clin and tuple(c["ss_file"].options) != opts:
                c["ss_file"].options = opts
            if clin and c["ss_file"].value not in opts:     # the newest, until the clinician picks one
                c["ss_file"].value = opts[0]

    # ------------------------------------------------------------------ report jobs (node thread)
    def request_report(self, rec: Path, cid: int) -> str:
        state, _ = self.report_state(rec)
        if state in ("running", "queued"):
            return f"a report of {rec.name} is already being made"
        self.queue.append((rec, cid))
        self.poll()
        return f"making the report of {rec.name}…"

    def poll(self) -> bool:
        """Start the next job when none runs; True when a job ended (the list changes)."""
        ended = False
        if self.job is not None:
            proc, rec, cid = self.job
            if proc.poll() is None:
                return False
            self.job = None
            ended = True
            ok = proc.returncode == 0
            why = ""
            if not ok:
                try:
                    why = json.loads(progress_path(rec).read_text()).get("error", "")
                except (OSError, ValueError):
                    why = f"exit {proc.returncode}"
            self.node.audit.record("session_report", ok=ok, reason=(f"report of {rec.name}" if ok else why)[:300],
                                   actor=self.node.roles.name_of(cid), role=self.node.roles.role_of(cid),
                                   address=self.node.addresses.get(cid, ""))
        if self.job is None and self.queue:
            rec, cid = self.queue.pop(0)
            try:
                progress_path(rec).unlink()
            except OSError:
                pass
            cmd = [sys.executable, "-m", "web.report_job", str(rec), str(report_path(rec)), str(progress_path(rec)),
                   "--reestimate-max-s", str(float(self.node.cfg["dashboard.report_reestimate_max_s"]))]
            self.job = (subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL),
                        rec, cid)
        return ended

    def close(self) -> None:
        if self.job is not None:
            self.job[0].terminate()
            try:
                self.job[0].wait(5)
            except subprocess.TimeoutExpired:
                self.job[0].kill()

    # ------------------------------------------------------------------ HTTP (the server thread)
    def route(self, connection, request):
        """A Response for ``/swingsafe/{report,download}/<token>/<file>``, else None (viser's)."""
        path = request.path.split("?", 1)[0]
        if not path.startswith(PREFIX):
            return None
        parts = path[len(PREFIX):].split("/", 2)
        if len(parts) != 3 or parts[0] not in ("report", "download"):
            return _respond(http.HTTPStatus.NOT_FOUND, b"not found\n")
        what, tok, rel = parts[0], parts[1], unquote(parts[2])
        cid = self.tokens.get(tok)
        if cid is None or not self.node.roles.is_clinician(cid):
            return _respond(http.HTTPStatus.FORBIDDEN, b"forbidden: the clinician role is needed\n")
        rec = self.resolve(rel)
        if rec is None:
            return _respond(http.HTTPStatus.NOT_FOUND, b"not a recording of this dashboard's folder\n")
        if what == "report":
            rp = report_path(rec)
            if not rp.is_file():
                return _respond(http.HTTPStatus.NOT_FOUND, b"no report yet: Make report in the Sessions panel\n")
            body, ctype, extra = rp.read_bytes(), "text/html; charset=utf-8", []
        else:
            body, ctype = rec.read_bytes(), "application/octet-stream"
            extra = [("Content-Disposition", f'attachment; filename="{rec.name}"')]
        self.served += 1
        self.node.inbox.put(("ss_served", cid, (what, rel)))
        return _respond(http.HTTPStatus.OK, body, ctype, extra)


def _respond(status: http.HTTPStatus, body: bytes, ctype: str = "text/plain; charset=utf-8", extra=()):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    h = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), ("Cache-Control", "no-store"),
                 ("X-Content-Type-Options", "nosniff"), *extra])
    return Response(status.value, status.phrase, h, body)
