"""Session summaries: what the dashboard's Sessions panel lists, written when a recording ends (issue 25).

The recorder counts, while it records, the swings (``toe_off`` events) and the trips (``truth/trips``)
of each controller (:class:`Tally`: only those rare messages are decoded).  When the recording ends —
stopped, SIGTERM, or cut by a full disk — it writes the summary twice:

* inside the recording, as the ``session_summary`` metadata record (it travels with the file);
* beside it, as ``REC.mcap.summary.json`` (:func:`write_sidecar`, written to a temporary name and
  renamed, so a half-written sidecar never exists): the list reads these small files only and
  never the recordings, so 200 recordings list in milliseconds.

A recording without a sidecar (made by ``simulate``, copied in, or cut before its sidecar could be
written) is listed from its MCAP summary section when it has one — the metadata records are read
through the summary's metadata index, not by reading the file — and the result is cached by path,
size and mtime; a file cut short (no summary) is listed as such, with ``swingsafe recover``.
"""
from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path

SIDECAR = ".summary.json"
CONTROLLERS = ("minjerk", "reactive")


def sidecar_path(rec: str | os.PathLike) -> Path:
    return Path(str(rec) + SIDECAR)


class Tally:
    """Swings and trips per controller, from the ``gait/events`` and ``truth/trips`` seen."""

    def __init__(self):
        self.swings: dict[str, int] = {}
        self.trips: dict[str, int] = {}
        self.tripped: dict[str, set] = {}

    def see(self, topic: str, kind: str, swing: int, controller: str) -> None:
        if topic == "gait/events" and kind == "toe_off":
            self.swings[controller] = self.swings.get(controller, 0) + 1
        elif topic == "truth/trips":
            self.trips[controller] = self.trips.get(controller, 0) + 1
            self.tripped.setdefault(controller, set()).add(swing)

    def summary(self, *, session: str, notes: str, rig: str, started_wall: float, stopped_wall: float,
                messages: int, cut: str = "") -> dict:
        ctrls = sorted(set(self.swings) | set(self.trips) | set(CONTROLLERS))
        return {"session": session, "notes": notes, "rig": rig,
                "started_utc": _utc(started_wall), "stopped_utc": _utc(stopped_wall),
                "started_wall": round(started_wall, 3), "duration_s": round(max(0.0, stopped_wall - started_wall), 3),
                "messages": int(messages),
                "swings": {c: self.swings.get(c, 0) for c in ctrls},
                "trips": {c: self.trips.get(c, 0) for c in ctrls},
                "tripped_swings": {c: len(self.tripped.get(c, ())) for c in ctrls},
                "cut": cut}


def _utc(wall: float) -> str:
    return datetime.fromtimestamp(wall, timezone.utc).isoformat(timespec="seconds") if wall > 0 else ""


def write_sidecar(rec: str | os.PathLike, summary: dict) -> Path:
    """``REC.mcap.summary.json`` with the recording's final size; atomic (temporary file, rename)."""
    rec = Path(rec)
    doc = dict(summary)
    try:
        doc["bytes"] = rec.stat().st_size
    except OSError:
        doc["bytes"] = 0
    out = sidecar_path(rec)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, sort_keys=True))
    os.replace(tmp, out)
    return out


# ---------------------------------------------------------------------- listing
_CACHE: dict[str, tuple[tuple[int, int], dict]] = {}


def _from_recording(p: Path) -> dict:
    """A recording without a sidecar: its metadata through the MCAP summary (no message is read)."""
    from services.common.mcap_read import read_summary_metadata

    md = read_summary_metadata(p)
    if md is None:
        return {"session": p.stem, "notes": "", "cut": "cut short (no summary): swingsafe recover " + p.name}
    s = md.get("session_summary")
    if s:
        out = {}
        for k, v in s.items():
            try:
                out[k] = json.loads(v) if k in ("swings", "trips", "tripped_swings", "messages", "duration_s",
                                                 "started_wall") else v
            except json.JSONDecodeError:
                out[k] = v
        return out
    sess = md.get("session", {})
    sim = md.get("swingsafe.simulate", {})
    summ = {k: v for k, v in md.get("swingsafe.simulate.summary", {}).items()}
    out = {"session": sess.get("session") or (f"simulate {sim.get('controller', '')}".strip() if sim else p.stem),
           "notes": sess.get("notes", ""), "started_utc": sess.get("started_utc", ""), "cut": ""}
    if sim:
        try:
            out["duration_s"] = float(sim.get("minutes", "0")) * 60.0
        except ValueError:
            pass
    if summ:
        try:
            out["swings_total"] = int(json.loads(summ.get("swings", "0")))
            out["trips_total"] = int(json.loads(summ.get("tripped_swings", "0")))
        except (ValueError, TypeError):
            pass
    return out


def describe(p: Path, base: Path) -> dict:
    """One row of the list: the sidecar's summary (or the recording's metadata, cached) and the file's
    name, size and modification time."""
    st = p.stat()
    row = None
    side = sidecar_path(p)
    try:
        row = json.loads(side.read_text())
    except (OSError, json.JSONDecodeError):
        key = str(p)
        hit = _CACHE.get(key)
        if hit is not None and hit[0] == (st.st_size, st.st_mtime_ns):
            row = dict(hit[1])
        else:
            try:
                row = _from_recording(p)
            except Exception as e:  # noqa: BLE001 - an unreadable file is a row saying so
                row = {"session": p.stem, "notes": "", "cut": f"unreadable: {e}"[:200]}
            _CACHE[key] = ((st.st_size, st.st_mtime_ns), dict(row))
    row["file"] = str(p.relative_to(base))
    row["bytes"] = st.st_size
    row["mtime"] = st.st_mtime
    if not row.get("started_utc"):
        row["started_utc"] = _utc(st.st_mtime)
    return row


def list_sessions(folder: str | os.PathLike, limit: int = 500) -> list[dict]:
    """The recordings of ``folder`` (and below), newest first (start time, else modification time)."""
    base = Path(folder)
    if not base.is_dir():
        return []
    files = list(base.rglob("*.mcap"))
    files.sort(key=lambda p: p.stat().st_mtime, reverse=True)
    rows = [describe(p, base) for p in files[:limit]]
    rows.sort(key=lambda r: (r.get("started_utc") or "", r["mtime"]), reverse=True)
    return rows


def fmt_duration(s) -> str:
    if not isinstance(s, (int, float)) or s <= 0:
        return "-"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


def fmt_bytes(n) -> str:
    n = float(n or 0)
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} GB"


def counts_text(row: dict) -> str:
    """'minjerk 12 / 3 · reactive 11 / 0' (swings / trips per controller), or the totals."""
    sw, tr = row.get("swings"), row.get("tripped_swings") or row.get("trips")
    if isinstance(sw, dict):
        parts = [f"{c} {sw.get(c, 0)} / {(tr or {}).get(c, 0)}" for c in sw if sw.get(c, 0) or (tr or {}).get(c, 0)]
        return " · ".join(parts) or "no swings"
    if "swings_total" in row:
        return f"{row['swings_total']} / {row.get('trips_total', 0)}"
    return "-"


__all__ = ["Tally", "write_sidecar", "sidecar_path", "list_sessions", "describe", "fmt_duration", "fmt_bytes",
           "counts_text"]
