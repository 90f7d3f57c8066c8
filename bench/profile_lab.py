"""Where each service of a live lab spends its time: ``python -m bench.profile_lab [--seconds S] [--out DIR]``.

Starts ``swingsafe up`` (the control services by default, as a child that dies with this process,
:class:`services.lab.child.LabChild`), lets it walk for ``--warmup`` seconds, then samples every
service (and the router, with ``--native``) with ``py-spy record`` for ``--seconds`` and prints, per
service, the functions with the most samples: their own time (``self``) and with what they call
(``incl``), as % of the samples.  py-spy samples wall time, idle waits included (``Bus.poll``'s
queue wait is a service at rest).  The raw stacks stay in DIR (``py-spy record -f raw``: one
flame-graph line per stack).  py-spy is not a dependency: ``pip install py-spy``.

Not a ``swingsafe bench`` stage (it reports samples, not timings); run it through the machine's
one-heavy-job queue like any live lab.
"""
from __future__ import annotations

import argparse
import collections
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SERVICES = "acquisition,estimation,prediction,planning"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def summarise(path: Path, top: int = 12) -> dict:
    """Self and inclusive sample shares of the functions in one py-spy raw file."""
    self_n: collections.Counter = collections.Counter()
    incl: collections.Counter = collections.Counter()
    total = 0
    for line in path.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack or not n.isdigit():
            continue
        n = int(n)
        total += n
        frames = stack.split(";")
        self_n[frames[-1]] += n
        for f in set(frames):
            incl[f] += n
    pct = (lambda c: [(round(100 * k / total, 1), f) for f, k in c.most_common(top)]) if total else (lambda c: [])
    return {"samples": total, "self": pct(self_n), "incl": pct(incl)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.profile_lab")
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--warmup", type=float, default=8.0)
    ap.add_argument("--services", default=SERVICES)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--out", default=None, help="folder for the raw stacks (default: a temporary one)")
    ap.add_argument("--native", action="store_true", help="also native frames (the router is all native)")
    a = ap.parse_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        print("profile_lab: py-spy is not installed (pip install py-spy)", file=sys.stderr)
        return 2
    from services.lab.child import LabChild
    from services.lab.supervisor import descendants

    out = Path(a.out or tempfile.mkdtemp(prefix="swingsafe-profile-"))
    out.mkdir(parents=True, exist_ok=True)
    with LabChild(out / "lab", services=a.services, port=_free_port(), router_port=_free_port(),
                  sets=["rig.controller=reactive", *a.sets], max_s=a.warmup + a.seconds + 300) as lab:
        time.sleep(a.warmup)
        pids = {}
        for p in descendants(lab.pid):
            try:
                args = Path(f"/proc/{p}/cmdline").read_bytes().decode(errors="replace").split("\0")
            except OSError:
                continue
            if "service" in args:
                pids[args[args.index("service") + 1]] = p
            elif any(x.endswith("services.lab.router") for x in args):
                pids["router"] = p
        spies = {name: subprocess.Popen([spy, "record", "-d", str(a.seconds), "-r", "250", "-f", "raw", "--nonblocking",
                                         *(["--native"] if a.native or name == "router" else []),
                                         "-o", str(out / f"{name}.txt"), "-p", str(pid)],
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                 for name, pid in pids.items()}
        for p in spies.values():
            p.wait(a.seconds + 60)
    for name in spies:
        f = out / f"{name}.txt"
        if not f.exists():
            print(f"== {name}: no samples (py-spy could not attach)")
            continue
        s = summarise(f)
        print(f"== {name}: {s['samples']} samples")
        for kind in ("self", "incl"):
            for share, fn in s[kind]:
                print(f"  {kind:>4} {share:5.1f}%  {fn[:110]}")
    print(f"raw stacks in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
