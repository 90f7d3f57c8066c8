"""The Sessions panel's goals (issue 25): 200 recordings listed in under 1 s, a 10-minute session's
report in under 30 s.

``python -m bench.bench_session_panel REC.mcap [--n 200] [--minutes 10] [--json]``

* **list**: ``REC`` hard-linked ``--n`` times into a folder with a summary sidecar each; the Sessions
  list (``services.recorder.sessions.list_sessions``) and its HTML (``web.sessions.Sessions.table_html``),
  median and p99 of 15 runs; and the same folder without sidecars (each file's metadata through its
  MCAP summary; the first listing, before the cache), for comparison;
* **report**: a ``--minutes`` session made of ``REC`` repeated back to back (rig and log times shifted,
  swing numbers continued), then ``web.report_job.make_report`` on it as the panel runs it (wall and
  CPU seconds; its process at normal priority here).

Load averages are printed with the figures.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace


def _pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def bench_list(rec: Path, n: int, d: Path) -> dict:
    from services.common.config import Config
    from services.recorder import sessions as S
    from web.sessions import Sessions

    folder = d / "list"
    folder.mkdir()
    for i in range(n):
        p = folder / f"session_{i:04d}.mcap"
        os.link(rec, p)
        t = 1_760_000_000 + 600 * i
        S.write_sidecar(p, S.Tally().summary(session=f"session {i}", notes="bench", rig="sim0", started_wall=t,
                                             stopped_wall=t + 300, messages=1))
    node = SimpleNamespace(rec_dir=folder, cfg=Config())
    ss = Sessions(node)
    list_ms, html_ms = [], []
    for _ in range(15):
        t0 = time.perf_counter()
        ss.refresh(force=True)
        t1 = time.perf_counter()
        ss.table_html(True, "tok")
        t2 = time.perf_counter()
        list_ms.append((t1 - t0) * 1e3)
        html_ms.append((t2 - t1) * 1e3)
    for p in folder.glob("*.summary.json"):
        p.unlink()
    S._CACHE.clear()
    t0 = time.perf_counter()
    rows = S.list_sessions(folder)
    cold = (time.perf_counter() - t0) * 1e3
    return {"recordings": n, "listed": len(ss.rows), "list_ms_median": round(statistics.median(list_ms), 2),
            "list_ms_p99": round(_pct(list_ms, 99), 2), "html_ms_median": round(statistics.median(html_ms), 2),
            "without_sidecars_first_list_ms": round(cold, 1), "without_sidecars_listed": len(rows)}


def _shift(v, dt: float, dswing: int):
    if isinstance(v, dict):
        out = {}
        for k, x in v.items():
            if k in ("t", "sensor_t") and isinstance(x, (int, float)):
                out[k] = round(x + dt, 6)
            elif k == "swing" and isinstance(x, int) and x >= 0:
                out[k] = x + dswing
            else:
                out[k] = _shift(x, dt, dswing)
        return out
    if isinstance(v, list):
        return [_shift(x, dt, dswing) for x in v]
    return v


def long_session(rec: Path, minutes: float, out: Path) -> float:
    """``rec`` repeated to ``minutes``; returns the span made, s."""
    import msgspec

    from services.common import mcap_io

    items = [(f"swingsafe/{r}/{nm}" if r else nm, bytes(data), lt)
             for r, nm, data, lt in mcap_io.read_messages(rec, decode=False, samples=False)]
    lt0, lt1 = items[0][2], items[-1][2]
    span = (lt1 - lt0) / 1e9 + 0.01
    swings = 0
    for _k, data, _lt in items:
        if b'"swing"' in data:
            try:
                swings = max(swings, int(msgspec.json.decode(data).get("swing", 0)))
            except Exception:  # noqa: BLE001
                pass
    copies = max(1, int(round(minutes * 60 / span)))
    enc, dec = msgspec.json.Encoder(), msgspec.json.Decoder()
    meta = mcap_io.read_metadata(rec)
    with mcap_io.McapWriter(out, metadata=meta) as w:
        for c in range(copies):
            dt, dsw = c * span, c * (swings + 1)
            for k, data, lt in items:
                if "/viz/" in k:
                    continue
                try:
                    doc = dec.decode(data)
                except msgspec.DecodeError:
                    continue
                w.write(k, enc.encode(_shift(doc, dt, dsw)), lt + int(dt * 1e9))
    return copies * span


def bench_report(rec: Path, minutes: float, d: Path) -> dict:
    from web.report_job import make_report

    long = d / "long.mcap"
    span = long_session(rec, minutes, long)
    w0, c0 = time.perf_counter(), time.process_time()
    rc = make_report(long, d / "long.html", d / "long.json", reestimate_max_s=120.0)
    return {"session_s": round(span, 1), "mb": round(long.stat().st_size / 1e6, 2), "exit": rc,
            "report_wall_s": round(time.perf_counter() - w0, 2), "report_cpu_s": round(time.process_time() - c0, 2),
            "progress": json.loads((d / "long.json").read_text())}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    as_json = "--json" in argv
    opts = {a.split("=", 1)[0]: a.split("=", 1)[1] for a in argv if a.startswith("--") and "=" in a}
    args = [a for a in argv if not a.startswith("--")]
    rec = Path(args[0])
    doc = {"source": str(rec), "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        doc["list"] = bench_list(rec, int(opts.get("--n", 200)), d)
        if "--no-report" not in argv:
            doc["report"] = bench_report(rec, float(opts.get("--minutes", 10)), d)
    doc["load_after"] = os.getloadavg()
    print(json.dumps(doc, indent=None if as_json else 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
