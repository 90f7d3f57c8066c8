"""MCAP writing: the recorder's write path, size per minute against write speed (issue 15).

``python -m bench.bench_mcap REC.mcap [--json]`` takes the messages of a recording as recorded (raw
JSON, batches whole), then

* **recorder**: writes them all again through ``McapWriter.write(key, payload, log_time)``, the
  recorder's call per received sample, three times; CPU µs per message and per second of rig time;
* **size**: the bytes per minute of rig time for chunk sizes and compressions the writer offers, and
  what each zstd level would give on the same chunks (recompressed here, timed per MB), side by side
  with its compression speed.

Runs against whatever ``services.common.mcap_io`` it imports, so the same file measures two source
trees (before/after).  Load averages are printed with the figures.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path


def _load(path):
    from services.common import mcap_io

    try:
        it = mcap_io.read_messages(path, decode=False, samples=False)
    except TypeError:   # a tree whose reader has no samples= (it gives batches whole anyway with decode=False)
        it = mcap_io.read_messages(path, decode=False)
    return [(f"swingsafe/{rig}/{name}" if rig else name, bytes(data), lt) for rig, name, data, lt in it]


def _write(path, items, **kw) -> float:
    from services.common import mcap_io

    c0 = time.process_time()
    with mcap_io.McapWriter(path, **kw) as w:
        write = w.write
        for k, data, lt in items:
            write(k, data, lt)
    return time.process_time() - c0


def recorder(items, d: Path, repeat: int = 3, **kw) -> dict:
    span_s = (items[-1][2] - items[0][2]) / 1e9 if items else 0.0
    cpu = []
    for i in range(repeat):
        cpu.append(_write(d / f"r{i}.mcap", items, **kw))
    cpu.sort()
    med = cpu[len(cpu) // 2]
    size = (d / "r0.mcap").stat().st_size
    return {"messages": len(items), "rig_s": round(span_s, 3), "cpu_s": round(med, 4),
            "cpu_us_per_msg": round(med / len(items) * 1e6, 3),
            "cpu_ms_per_rig_s": round(med / span_s * 1e3, 3) if span_s else None,
            "mb_per_min": round(size / span_s * 60 / 1e6, 3) if span_s else None}


def sizes(items, d: Path) -> dict:
    """Size per minute for the writer's options, and zstd levels on the same chunk contents."""
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    span_s = (items[-1][2] - items[0][2]) / 1e9
    per_min = 60.0 / span_s / 1e6
    out = {"writer": [], "zstd_levels": []}
    rows = [("zstd", lv, cs) for lv in (1, 3, 9, 19) for cs in (1 << 20, 4 << 20)]
    rows += [("zstd", 1, 256 << 10), ("lz4", None, 1 << 20), (None, None, 1 << 20)]
    for comp, lv, cs in rows:
        p = d / f"s_{comp}_{lv}_{cs}.mcap"
        kw = {"compression": comp, "chunk_size": cs}
        if lv is not None:
            kw["zstd_level"] = lv
        try:
            cpu = _write(p, items, **kw)
        except TypeError:       # a tree whose writer has no zstd_level
            continue
        out["writer"].append({"compression": comp or "none", "zstd_level": lv, "chunk_kib": cs >> 10,
                              "mb_per_min": round(p.stat().st_size * per_min, 3),
                              "write_cpu_ms_per_rig_s": round(cpu / span_s * 1e3, 2)})
    # the chunks of an uncompressed 1 MiB-chunk file, recompressed at each level
    p = d / "s_None_None_1048576.mcap"
    raw, overhead = [], p.stat().st_size
    with open(p, "rb") as fh:
        for rec in StreamReader(fh, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                raw.append(rec.data)
                overhead -= len(rec.data)
    total = sum(len(r) for r in raw)
    for level in (1, 3, 6, 9, 12, 15, 19):
        c = zstandard.ZstdCompressor(level=level)
        t0 = time.process_time()
        comp = sum(len(c.compress(r)) for r in raw)
        dt = time.process_time() - t0
        out["zstd_levels"].append({"level": level, "mb_per_min": round((comp + overhead) * per_min, 3),
                                   "compress_mb_per_cpu_s": round(total / 1e6 / dt, 1),
                                   "compress_cpu_ms_per_rig_s": round(dt / span_s * 1e3, 2)})
    out["uncompressed_chunk_mb_per_min"] = round(total * per_min, 3)
    out["index_and_summary_mb_per_min"] = round(overhead * per_min, 3)
    return out


def by_topic(items) -> dict:
    span_s = (items[-1][2] - items[0][2]) / 1e9
    acc: dict[str, list[int]] = {}
    for k, data, _ in items:
        a = acc.setdefault(k.split("/", 2)[-1], [0, 0])
        a[0] += 1
        a[1] += len(data)
    return {k: {"msgs_per_s": round(n / span_s, 1), "raw_mb_per_min": round(b / span_s * 60 / 1e6, 3)}
            for k, (n, b) in sorted(acc.items(), key=lambda kv: -kv[1][1])}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    as_json = "--json" in argv
    only = [a.split("=", 1)[1] for a in argv if a.startswith("--only=")]
    args = [a for a in argv if not a.startswith("--")]
    items = _load(args[0])
    doc = {"source": args[0], "tree": str(Path(__file__).resolve().parents[1]), "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        if not only or "recorder" in only:
            doc["recorder"] = recorder(items, d)
            if "--no-views" in argv:      # the same without the viz/* channels (a tree that has them)
                doc["recorder_no_views"] = recorder(items, d, foxglove=False)
        if not only or "sizes" in only:
            doc["sizes"] = sizes(items, d)
        if not only or "topics" in only:
            doc["topics"] = by_topic(items)
    doc["load_after"] = os.getloadavg()
    print(json.dumps(doc, indent=None if as_json else 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
