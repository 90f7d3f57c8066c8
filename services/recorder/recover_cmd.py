"""``swingsafe recover REC.mcap [--out FIXED.mcap]``: rebuild the summary and index of a recording cut short."""
from __future__ import annotations

from pathlib import Path

from services.common import mcap_io
from services.common.errors import UserError

HELP = "rebuild the summary/index of a recording cut short (writes a fixed copy)"


def add_arguments(p) -> None:
    p.add_argument("recording", metavar="REC.mcap")
    p.add_argument("--out", metavar="FILE", help="fixed file (default: REC.recovered.mcap beside it)")


def run(args, cfg) -> int:
    src = Path(args.recording)
    dst = Path(args.out) if args.out else src.with_suffix(".recovered.mcap")
    before = mcap_io.info(src)   # raises UserError for a missing or non-MCAP file
    if before.messages == 0 and not before.schemas:
        raise UserError(f"{src}: no complete chunk to recover")
    after = mcap_io.recover(src, dst)
    state = "was complete" if before.complete else "was cut short"
    print(f"{src} {state}; wrote {dst}: {after.messages} messages on {len(after.counts)} channels"
          + (f", {(after.end_ns - after.start_ns) / 1e9:.3f} s" if after.start_ns is not None else ""))
    for k, n in sorted(after.counts.items()):
        print(f"  {k}: {n}")
    return 0
