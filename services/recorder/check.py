"""Losslessness of a recording: recorded messages per topic against the publishers' own counters.

Publishers report cumulative counts in their ``status/{service}`` counters as ``pub.<topic>`` or
``published.<topic>``; the recorder stores the last counters it saw in the ``session_end``
metadata record.  A topic whose publisher kept publishing after its last heartbeat can show more
recorded than published; ``lost`` counts only the other way.
"""
from __future__ import annotations

import json
from pathlib import Path

from schemas.topics import split_key
from services.common import mcap_io

PREFIXES = ("pub.", "published.")


def lossless_report(path: str | Path) -> dict[str, dict[str, int | None]]:
    """Per topic (``rig/topic`` when several rigs were recorded): published, recorded, lost."""
    inf = mcap_io.info(path)
    end = inf.metadata.get("session_end", {})
    try:
        pubc = json.loads(end.get("publisher_counters", "{}"))
    except json.JSONDecodeError:
        pubc = {}
    rigs = set()
    recorded: dict[tuple[str, str], int] = {}
    for k, n in inf.counts.items():
        try:
            rig, name = split_key(k)
        except ValueError:
            continue
        rigs.add(rig)
        recorded[(rig, name)] = n
    default_rig = next(iter(rigs)) if len(rigs) == 1 else ""
    published: dict[tuple[str, str], int] = {}
    for label, counters in pubc.items():
        rig = label.split("/", 1)[0] if not label.startswith("status/") else default_rig
        for ck, v in (counters or {}).items():
            for p in PREFIXES:
                if ck.startswith(p):
                    key = (rig, ck[len(p):])
                    published[key] = published.get(key, 0) + int(v)
    out = {}
    for key in sorted(set(recorded) | set(published)):
        rec = recorded.get(key, 0)
        pub = published.get(key)
        name = key[1] if len(rigs) <= 1 else f"{key[0]}/{key[1]}"
        out[name] = {"published": pub, "recorded": rec, "lost": None if pub is None else max(0, pub - rec)}
    return out
