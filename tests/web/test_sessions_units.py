"""The Sessions panel's pieces without a browser: list, links only for clinicians, the HTTP routes'
refusals, the report job (issue 25)."""
from __future__ import annotations

import json
import queue
import shutil
import time
from pathlib import Path
from types import SimpleNamespace

from services.common.config import Config
from services.recorder import sessions as S
from web import sessions as W
from web.report_job import make_report

SAMPLE = Path(__file__).resolve().parents[2] / "recordings" / "samples" / "walking_10s.mcap"


class _Roles:
    def __init__(self):
        self.clin = set()

    def is_clinician(self, cid):
        return cid in self.clin

    def name_of(self, cid):
        return f"u{cid}"

    def role_of(self, cid):
        return "clinician" if cid in self.clin else "viewer"


class _Audit:
    def __init__(self):
        self.entries = []

    def record(self, event, **kw):
        self.entries.append((event, kw))


def _node(folder):
    return SimpleNamespace(rec_dir=Path(folder), cfg=Config(), roles=_Roles(), audit=_Audit(), addresses={},
                           inbox=queue.SimpleQueue())


def _req(path):
    return SimpleNamespace(path=path, headers={})


def _folder(tmp_path, n=3):
    d = tmp_path / "rec"
    d.mkdir()
    for i in range(n):
        p = d / f"walk {i}.mcap"
        shutil.copy(SAMPLE, p)
        t = 1_750_000_000 + 60 * i
        S.write_sidecar(p, S.Tally().summary(session=f"walk <{i}>", notes="n", rig="sim0", started_wall=t,
                                             stopped_wall=t + 10, messages=1))
    return d


def test_viewers_get_the_list_only_and_clinicians_links(tmp_path):
    node = _node(_folder(tmp_path))
    ss = W.Sessions(node)
    ss.refresh(force=True)
    viewer = ss.table_html(False)
    assert viewer.count("<tr data-file") == 3 and "href" not in viewer and "walk &lt;2&gt;" in viewer
    assert viewer.index("walk 2.mcap") < viewer.index("walk 0.mcap")          # newest first
    node.roles.clin.add(7)
    tok = ss.token_for(7)
    clin = ss.table_html(True, tok)
    assert clin.count(f"/swingsafe/download/{tok}/walk%200.mcap") == 1 and "data-report='none'" in clin


def test_routes_refuse_without_the_clinician_role_and_outside_the_folder(tmp_path):
    d = _folder(tmp_path)
    (tmp_path / "secret.mcap").write_bytes(b"x")
    node = _node(d)
    ss = W.Sessions(node)
    assert ss.route(None, _req("/")) is None                       # viser's page
    tok = ss.token_for(5)                                          # minted, but 5 is no clinician
    assert ss.route(None, _req(f"/swingsafe/download/{tok}/walk%200.mcap")).status_code == 403
    assert ss.route(None, _req("/swingsafe/download/forged/walk%200.mcap")).status_code == 403
    node.roles.clin.add(5)
    ok = ss.route(None, _req(f"/swingsafe/download/{tok}/walk%200.mcap"))
    assert ok.status_code == 200 and ok.body == (d / "walk 0.mcap").read_bytes()
    assert "attachment" in ok.headers["Content-Disposition"]
    assert node.inbox.get_nowait() == ("ss_served", 5, ("download", "walk 0.mcap"))
    for bad in ("../secret.mcap", "%2e%2e/secret.mcap", "walk%200.mcap.summary.json"):
        assert ss.route(None, _req(f"/swingsafe/download/{tok}/{bad}")).status_code == 404, bad
    assert ss.route(None, _req(f"/swingsafe/report/{tok}/walk%200.mcap")).status_code == 404    # not made yet
    node.roles.clin.discard(5)                                     # logged out: the same link is refused
    assert ss.route(None, _req(f"/swingsafe/download/{tok}/walk%200.mcap")).status_code == 403


def test_report_job_progress_and_output(tmp_path):
    rec = _folder(tmp_path, 1) / "walk 0.mcap"
    out, prog = W.report_path(rec), W.progress_path(rec)
    assert make_report(rec, out, prog, reestimate_max_s=0.0) == 0
    pr = json.loads(prog.read_text())
    assert pr["done"] and pr["frac"] == 1.0 and not pr["error"]
    text = out.read_text()
    assert "walk 0.mcap" in text and "left out for sessions over 0 s" in text
    bad = tmp_path / "junk.mcap"
    bad.write_bytes(b"junk")
    assert make_report(bad, tmp_path / "j.html", tmp_path / "j.json") == 2
    assert json.loads((tmp_path / "j.json").read_text())["error"] and not (tmp_path / "j.html").exists()


def test_sessions_runs_one_job_and_audits_it(tmp_path):
    d = _folder(tmp_path, 2)
    node = _node(d)
    node.cfg.set("dashboard.report_reestimate_max_s", 0.0)
    node.roles.clin.add(3)
    ss = W.Sessions(node)
    a, b = d / "walk 0.mcap", d / "walk 1.mcap"
    ss.request_report(a, 3)
    ss.request_report(b, 3)
    assert ss.report_state(a)[0] == "running" and ss.report_state(b)[0] == "queued"
    assert "already" in ss.request_report(a, 3)
    deadline = time.monotonic() + 240
    while (ss.job is not None or ss.queue) and time.monotonic() < deadline:
        ss.poll()
        time.sleep(0.2)
    assert ss.report_state(a)[0] == "ready" and ss.report_state(b)[0] == "ready"
    assert [e[0] for e in node.audit.entries] == ["session_report", "session_report"]
    assert all(e[1]["ok"] for e in node.audit.entries)
