"""``swingsafe up [--port 8080] [--config F]``: the live lab on one machine.

1. an embedded zenoh router (``python -m services.lab.router``) on 127.0.0.1:``lab.router_port``,
   plain tcp (``lab.security = "none"``) or the lab configuration of ``deploy/`` (``"lab"``);
2. every service of ``lab.services`` as its own OS process, ``swingsafe service NAME``,
   a client of that router, with the same configuration (``--config`` + ``--set``);
3. the dashboard on http://127.0.0.1:PORT, with the clinician passcode, printed once the
   dashboard accepts connections (``services.lab.announce``); readiness to systemd then;
4. at the first start, the GP model of the default user before the control services.

One lab per state folder (``lab.state_dir``): ``up`` holds its lock (``services.lab.state``);
a second ``up`` there is refused, naming the running lab.  What is started is worked out by
``services.lab.plan``, supervised by ``services.lab.supervision``.  SIGINT, SIGTERM or SIGHUP
stop everything within ``lab.stop_timeout_s`` (3 s): the services first (the recorder
finalises its file), then the router; nothing is left behind.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path

from services.common.errors import UserError
from services.lab.announce import Announcer, DashboardAnnouncer  # noqa: F401 - DashboardAnnouncer: re-exported
from services.lab.plan import PER_RIG, SECRET_ENV, LabPlan  # noqa: F401 - re-exported
from services.lab.ports import in_use, port_free, wait_port

HELP = "run the live lab: embedded router, every service as its own process, the dashboard"

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def add_arguments(p) -> None:
    p.add_argument("--port", type=int, default=None, help="dashboard port (default dashboard.port, 8080)")
    p.add_argument("--services", default=None, help="comma-separated services to start (default lab.services)")
    p.add_argument("--security", choices=("none", "lab"), default=None, help="embedded router security "
                   "(default lab.security)")
    p.add_argument("--source", choices=("sim", "replay", "osl"), default=None,
                   help="acquisition source (sets acquisition.source); osl with lab.join set: only the acquisition, "
                        "on the leg's computer, joining the clinic PC's router (deploy/REAL_LEG.md)")
    p.add_argument("--max-s", type=float, default=None, help=argparse.SUPPRESS)  # tests: stop after N s


def _lock(cfg):
    from services.lab.state import Busy, LabLock

    try:
        lock = LabLock(Path(cfg["lab.state_dir"]).resolve()).acquire()
    except Busy as e:
        raise UserError(str(e)) from None
    if lock.stale:
        print(f"swingsafe up: took over {lock.state} from a lab that ended without releasing it "
              f"(pid {lock.stale.get('pid', '?')})", file=sys.stderr, flush=True)
    return lock


def _check_ports(plan: LabPlan) -> None:
    if not plan.join and not port_free(plan.router_port):
        raise UserError(in_use("lab.router_port", plan.router_port, "choose another with --set lab.router_port=N"))
    if "dashboard" in plan.services and not port_free(plan.port):
        raise UserError(in_use("--port", plan.port, "choose another with --port N"))


def _run_locked(args, cfg, lock, stop_now, stop_at):
    from services.lab.supervision import LabStatus, stop, supervise
    from services.lab.supervisor import Supervisor

    services = args.services
    if getattr(args, "source", None):
        cfg.set("acquisition.source", args.source)
        if args.source == "osl" and cfg["lab.join"] and services is None:
            services = "acquisition"            # the leg's computer: its acquisition only, the lab elsewhere
    plan = LabPlan(cfg, args.port, services, args.security)
    _check_ports(plan)
    lock.update(state=str(plan.state), endpoint=plan.endpoint, security=plan.security, services=plan.services,
                rigs=plan.rigs, log_dir=str(plan.log_dir), bus=plan.bus_overrides("lab"),
                dashboard="dashboard" in plan.services)
    ann = Announcer(plan, lock)
    status = LabStatus(plan, on_status=ann.on_status if ann.dash is not None else None)
    sup = Supervisor(plan.specs(), backoff_initial_s=cfg["lab.backoff_initial_s"],
                     backoff_max_s=cfg["lab.backoff_max_s"], stable_after_s=cfg["lab.stable_after_s"],
                     log_dir=plan.log_dir, on_event=status.event)
    try:
        sup.start()
        lock.update(children=sup.pids())          # before readiness: who waits for it may read them
        if not plan.join and not wait_port(plan.router_port, 10.0, stop_now.is_set) and not stop_now.is_set():
            raise UserError(f"the embedded router did not start; see {plan.log_dir / 'router.log'}")
        if not stop_now.is_set():
            status.open()
            ann.banner()
            supervise(plan, sup, status, ann, stop_now.is_set, args.max_s, lock)
    finally:
        t0 = stop_at[0] if stop_at else time.monotonic()
        codes = stop(plan, sup, status, ann, t0)
    return t0, codes


def run(args, cfg) -> int:
    stop_now = threading.Event()
    stop_at: list[float] = []

    def on_signal(*_):
        if not stop_at:
            stop_at.append(time.monotonic())
        stop_now.set()

    # before anything starts: a signal from now on is a clean stop, not a half-started lab left behind
    old = {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}
    try:
        lock = _lock(cfg)
        try:
            t0, codes = _run_locked(args, cfg, lock, stop_now, stop_at)
        finally:
            lock.release()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    took = time.monotonic() - t0
    print(f"SwingSafe lab stopped in {took:.2f} s ({', '.join(f'{n}={c}' for n, c in codes.items())})", flush=True)
    return 0
