"""``swingsafe stop``: stop the lab running on this state folder cleanly, from another terminal.

SIGTERM to the ``up`` that holds the state folder's lock (``lab.json`` names it): it stops its
services in order (the recorder finalises its file), then the router, and releases the lock.
Done when the lock is free and the process gone.  A lab that has not stopped after
``--timeout`` is SIGKILLed (its children die with it, ``PR_SET_PDEATHSIG``) and ``stop`` exits 1.
No lab running is not an error (exit 0), as ``systemctl stop``.
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from services.common.errors import UserError

HELP = "stop the running lab cleanly (from another terminal)"


def add_arguments(p) -> None:
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds to wait for a clean stop before SIGKILL (default lab.stop_timeout_s + 10)")


def _gone(folder: Path, pid: int, timeout_s: float) -> bool:
    from services.lab import state

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not state.pid_alive(pid) and not state.held(folder):
            return True
        time.sleep(0.05)
    return False


def run(args, cfg) -> int:
    from services.lab import state

    folder = Path(cfg["lab.state_dir"]).resolve()
    if not state.held(folder):
        print(f"no lab running on {folder}", flush=True)
        return 0
    pid = int(state.read_info(folder).get("pid") or 0)
    if pid <= 0 or pid == os.getpid():
        raise UserError(f"{folder / state.INFO}: the running lab's pid is missing")
    timeout = args.timeout if args.timeout is not None else cfg["lab.stop_timeout_s"] + 10.0
    t0 = time.monotonic()
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    except PermissionError:
        raise UserError(f"the lab on {folder} (pid {pid}) belongs to another user") from None
    if _gone(folder, pid, timeout):
        print(f"SwingSafe lab (pid {pid}) on {folder} stopped in {time.monotonic() - t0:.2f} s", flush=True)
        return 0
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    ok = _gone(folder, pid, 5.0)
    print(f"swingsafe stop: the lab (pid {pid}) did not stop within {timeout:.0f} s; "
          + ("killed" if ok else "and is still there after SIGKILL"), flush=True)
    return 1
