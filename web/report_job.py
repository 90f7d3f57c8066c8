"""One recording's HTML report, made in the background for the dashboard's Sessions panel (issue 25).

``python -m web.report_job REC.mcap OUT.html PROGRESS.json [--reestimate-max-s S]`` runs ``analyze``'s
report (:func:`services.analysis.analyze_cmd.analyze_files`) in a process of its own, at low priority,
so a live lab keeps its cores; it writes its stage and fraction done to ``PROGRESS.json``
(``{"stage", "frac", "done", "error"}``, replaced atomically) for the dashboard to show.  The report
is written to a temporary name and renamed, so a half-written report is never served.

The estimation block (the recording read again and the EKF re-run with and without the LIDAR) costs
about as much CPU as the session lasted; for a session longer than ``--reestimate-max-s`` it is left
out (the report says so); ``swingsafe analyze --report`` computes it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def _progress(path: Path, **doc) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"wall_time": time.time(), **doc}))
    os.replace(tmp, path)


def make_report(rec: Path, out: Path, progress: Path, reestimate_max_s: float = 120.0) -> int:
    from services.analysis import metrics, plots
    from services.analysis import report as rep
    from services.analysis.analyze_cmd import check_recordings, clean
    from services.analysis.session import Session
    from services.common import mcap_io
    from services.common.config import Config

    try:
        _progress(progress, stage="checking the recording", frac=0.02, done=False, error="")
        check_recordings([rec])
        inf = mcap_io.info(rec)        # the summary's statistics: no message is read
        span = (inf.end_ns - inf.start_ns) / 1e9 if inf.start_ns is not None else 0.0
        _progress(progress, stage="reading the recording", frac=0.05, done=False, error="")
        sessions = [Session.load(rec)]
        cfg = Config()
        estimation = True
        note = ""
        if reestimate_max_s >= 0 and span > reestimate_max_s:
            # the estimation block re-reads the recording and re-runs the EKF: as long as the session again
            cfg.set("analysis.reestimate", False)
            estimation = False
            note = (f"the estimation RMSE (the EKF re-run with and without the LIDAR) is left out for sessions "
                    f"over {reestimate_max_s:g} s (this one: {span:.0f} s); `swingsafe analyze --report` computes it")
        _progress(progress, stage="metrics" + ("" if note else " and the EKF re-run without the LIDAR"),
                  frac=0.45, done=False, error="")
        keep: dict = {}
        doc = clean(metrics.analyze(sessions, cfg, estimation=estimation, keep=keep))
        if note:
            doc.setdefault("estimation", {})["note"] = note
        _progress(progress, stage="figures", frac=0.7, done=False, error="")
        ctx = plots.Context(sessions, keep["swings"], cfg, keep.get("no_lidar", {}),
                            keep.get("with_lidar", {}))
        drawn = plots.draw_all(ctx, None)
        doc["figures"] = {d.name: ("ok" if d.png else "skipped") + (f": {d.note}" if d.note else "") for d in drawn}
        _progress(progress, stage="writing the report", frac=0.95, done=False, error="")
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(rep.render(doc, drawn, title=f"SwingSafe session report: {rec.name}", sources=[str(rec)]))
        os.replace(tmp, out)
        _progress(progress, stage="done", frac=1.0, done=True, error="")
        return 0
    except Exception as e:  # noqa: BLE001 - the dashboard shows why, in one line
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        _progress(progress, stage="failed", frac=1.0, done=True, error=msg[:300])
        return 2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("out")
    ap.add_argument("progress")
    ap.add_argument("--reestimate-max-s", type=float, default=120.0)
    a = ap.parse_args(argv)
    try:
        os.nice(10)              # the live lab first
    except OSError:
        pass
    return make_report(Path(a.recording), Path(a.out), Path(a.progress), a.reestimate_max_s)


if __name__ == "__main__":
    sys.exit(main())
