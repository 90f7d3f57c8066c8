"""``swingsafe up [--port 8080] [--config F]``: the live lab on one machine.

1. an embedded zenoh router (``python -m services.lab.router``) on 127.0.0.1:``lab.router_port``,
   plain tcp (``lab.security = "none"``) or the lab configuration of ``deploy/`` (``"lab"``);
2. every service of ``lab.services`` as its own OS process, ``swingsafe service NAME``,
   a client of that router, with the same configuration (``--config`` + ``--set``);
3. the dashboard on http://127.0.0.1:PORT, with the clinician passcode
   (``dashboard.passcode``, or generated at first start and kept in ``lab.state_dir``);
   both are printed once the dashboard accepts connections, with the port it really
   took (viser takes the next free one if PORT is busy);
4. at the first start, the GP model of the default user (``services.lab.train_default``,
   about 30 s, cached in ``lab.state_dir``) before the control services, which then use it.

Every child is supervised (``services.lab.supervisor``): a crash is restarted with
exponential backoff and published on ``status/lab`` (counters ``restarts.NAME`` and
``alive.NAME``, the crash in ``last_error``), so the dashboard shows it.  Ctrl-C or
SIGTERM stops everything within ``lab.stop_timeout_s`` (3 s): the services first (the
recorder finalises its file), then the router; nothing is left behind.
"""
from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from services.common.config import Config, to_toml
from services.common.errors import UserError

HELP = "run the live lab: embedded router, every service as its own process, the dashboard"

SECRET_ENV = "SWINGSAFE_LAB_SECRET"
PER_RIG = ("acquisition", "estimation", "prediction", "planning")   # one per rig; recorder, dashboard: one


def add_arguments(p) -> None:
    p.add_argument("--port", type=int, default=None, help="dashboard port (default dashboard.port, 8080)")
    p.add_argument("--services", default=None, help="comma-separated services to start (default lab.services)")
    p.add_argument("--security", choices=("none", "lab"), default=None, help="embedded router security "
                   "(default lab.security)")
    p.add_argument("--max-s", type=float, default=None, help=argparse.SUPPRESS)  # tests: stop after N s


# ----------------------------------------------------------------------------- state
def _private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def _read_or_make(path: Path, make) -> tuple[str, bool]:
    """The secret kept in ``path``, or a new one written there (0600). Returns (value, created)."""
    if path.exists():
        v = path.read_text().strip()
        if v:
            return v, False
    v = make()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(v + "\n")
    return v, True


def _new_passcode() -> str:
    try:
        from web.auth import new_passcode

        return new_passcode()
    except ImportError:
        return secrets.token_urlsafe(9)


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _wait_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


# ----------------------------------------------------------------------------- plan
class LabPlan:
    """Everything ``up`` will start, worked out before anything starts (testable without running it)."""

    def __init__(self, cfg: Config, port: int | None = None, services: str | None = None,
                 security: str | None = None):
        from schemas import topics

        self.cfg = cfg
        self.state = _private_dir(Path(cfg["lab.state_dir"]).resolve())
        ignore = self.state / ".gitignore"
        if not ignore.exists():          # secrets, logs and models live here: never commit them
            ignore.write_text("# written by `swingsafe up`: the lab's secrets, logs and models\n*\n")
        self.run_dir = _private_dir(self.state / "run")
        self.log_dir = _private_dir(self.state / "logs")
        self.security = security or cfg["lab.security"]
        self.port = int(port if port is not None else cfg["dashboard.port"])
        self.router_port = int(cfg["lab.router_port"])
        names = [s.strip() for s in (services or cfg["lab.services"]).split(",") if s.strip()]
        bad = [n for n in names if n not in topics.SERVICES]
        if bad:
            raise UserError(f"lab.services: unknown service {bad[0]!r}; one of {', '.join(topics.SERVICES)}")
        self.services = names
        rigs = [r.strip() for r in (cfg["lab.rigs"] or cfg["bus.rig"]).split(",") if r.strip()]
        for r in rigs:
            topics.key(r, "x")            # refuses a bad rig name
        if len(set(rigs)) != len(rigs):
            raise UserError(f"lab.rigs: a rig is named twice in {cfg['lab.rigs']!r}")
        self.rigs = rigs
        env_secret = os.environ.get(SECRET_ENV, "")
        if env_secret:
            self.lab_secret, self.secret_created = env_secret, False
        else:
            self.lab_secret, self.secret_created = _read_or_make(self.state / "lab-secret", lambda: secrets.token_hex(32))
        if cfg["dashboard.passcode"]:
            self.passcode, self.passcode_created = cfg["dashboard.passcode"], False
        else:
            self.passcode, self.passcode_created = _read_or_make(self.state / "passcode", _new_passcode)
        self.gp_model, self.gp_train = self._gp_model()
        if self.security == "lab":
            from services.lab.provision import provision

            self.secrets_dir = self.state / "secrets"
            provision(self.secrets_dir, router=f"tls/localhost:{self.router_port}",
                      listen=f"tls/127.0.0.1:{self.router_port}", keep_existing=True)
            self.endpoint = f"tls/localhost:{self.router_port}"
        else:
            self.secrets_dir = None
            self.endpoint = f"tcp/127.0.0.1:{self.router_port}"

    def _gp_model(self) -> tuple[Path | None, bool]:
        """(model file for the prediction service, whether up must train it first)."""
        cfg = self.cfg
        if "prediction" not in self.services or "gp.model_path" not in cfg._reg:
            return None, False
        if cfg["gp.model_path"]:
            return Path(cfg["gp.model_path"]).resolve(), False
        path = Path(cfg["lab.gp_model"]).resolve() if cfg["lab.gp_model"] else self.state / "gp-default.json"
        return path, not path.exists()

    @property
    def url(self) -> str:
        return self.url_for(self.port)

    def url_for(self, port: int) -> str:
        host = self.dashboard_host
        return f"http://{'[' + host + ']' if ':' in host else host}:{port}"

    @property
    def dashboard_host(self) -> str:
        """Where the dashboard can be reached on this machine (a wildcard bind is reached on loopback)."""
        host = self.cfg["dashboard.host"]
        return "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host

    def bus_overrides(self, name: str) -> dict:
        if self.security == "lab":
            return {"bus.mode": "client", "bus.connect": "",
                    "bus.config_file": str(self.secrets_dir / f"zenoh-lab-client-{name}.json5")}
        return {"bus.mode": "client", "bus.connect": self.endpoint, "bus.config_file": ""}

    def children(self) -> list[tuple[str, str, str]]:
        """(child name, service, rig): the per-rig services once per rig (``planning@sim1``), the others once."""
        out = []
        for i, rig in enumerate(self.rigs):
            for name in self.services:
                if name in PER_RIG or i == 0:
                    out.append((name if i == 0 else f"{name}@{rig}", name, rig))
        return out

    def child_config(self, name: str, rig: str | None = None) -> Path:
        """The whole configuration of one child as TOML (0600): the user's, plus the bus and the port."""
        service = name.split("@", 1)[0]
        c = self.cfg.copy()
        c.update(self.bus_overrides(service))
        c.set("bus.rig", rig or self.rigs[0])
        if rig and rig != self.rigs[0] and "rig.seed" in c._reg:
            c.set("rig.seed", (c["rig.seed"] + self.rigs.index(rig)) % (2 ** 31 - 1))   # rigs walk differently
        if len(self.rigs) > 1:
            if "recorder.all_rigs" in c._reg:
                c.set("recorder.all_rigs", True)
            if "dashboard.rigs" in c._reg:
                c.set("dashboard.rigs", ",".join(self.rigs))
        c.set("dashboard.port", self.port)
        if service == "prediction" and self.gp_model is not None and self.gp_model.exists():
            c.set("gp.model_path", str(self.gp_model))
        if service == "dashboard":
            c.set("dashboard.passcode", self.passcode)
        else:
            c.set("dashboard.passcode", "")
        values = {k: v for k, v in c.as_dict().items() if not k.startswith("lab.")}
        path = self.run_dir / f"{name}.toml"
        _write_private(path, to_toml(values))
        return path

    def env(self) -> dict[str, str]:
        e = dict(os.environ)
        e[SECRET_ENV] = self.lab_secret
        e.setdefault("PYTHONUNBUFFERED", "1")
        return e

    def priority(self, name: str):
        from services.lab import priority

        return priority.for_service(name, self.cfg)

    def specs(self):
        from services.lab.supervisor import ChildSpec

        env = self.env()

        def spec(name: str, argv: list[str], **kw) -> ChildSpec:
            return ChildSpec(name, argv, env=env, priority=self.priority(name), **kw)

        router = [sys.executable, "-m", "services.lab.router"]
        if self.security == "lab":
            router += ["--config", str(self.secrets_dir / "zenoh-lab-router.json5")]
        else:
            router += ["--listen", self.endpoint]
        out = [spec("router", router, stop_stage=1)]
        if self.gp_train:
            out.append(spec("gp-train", [sys.executable, "-m", "services.lab.train_default",
                                         "--out", str(self.gp_model),
                                         "--config", str(self.child_config("gp-train"))], restart=False))
        for child, service, rig in self.children():
            # the first start trains the GP model before the control loop runs, with the CPU to itself
            out.append(spec(child, [sys.executable, "-m", "services.cli", "service", service,
                                    "--config", str(self.child_config(child, rig))],
                            deferred=self.gp_train and service in PER_RIG))
        return out


# ----------------------------------------------------------------------------- the dashboard's address
def _accepts(host: str, port: int, timeout_s: float = 1.0) -> bool:
    """The port answers an HTTP request (a bare connect would leave a failed handshake in viser's log)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(f"GET / HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode())
            return s.recv(16).startswith(b"HTTP/")
    except OSError:
        return False


class DashboardAnnouncer:
    """The dashboard's real address, printed (with the passcode) once it accepts connections.

    The port comes from the dashboard itself: its heartbeat (``status/dashboard``,
    ``counters.port``), or else the line ``dashboard: serving on URL`` in its log; viser takes
    the next free port when the one asked for is busy.  :meth:`poll` returns the URL once,
    when that port accepts a TCP connection; again if a restarted dashboard moved.
    """

    SERVING = "dashboard: serving on "

    def __init__(self, plan: LabPlan, log_file: Path | None = None):
        self.plan = plan
        self.log_file = log_file
        self.port: int | None = None          # reported by the dashboard
        self.announced: int | None = None
        try:                                  # the log is appended to: earlier runs' lines are not this one's
            self._log_pos = log_file.stat().st_size if log_file is not None else 0
        except OSError:
            self._log_pos = 0

    def on_status(self, st) -> None:
        if st.service == "dashboard":
            p = (st.counters or {}).get("port")
            if p and 0 < p < 65536:
                self.port = int(p)

    def _from_log(self) -> None:
        f = self.log_file
        if f is None or not f.exists():
            return
        try:
            with open(f, "rb") as fh:
                fh.seek(self._log_pos)
                chunk = fh.read(1 << 16)
        except OSError:
            return
        cut = chunk.rfind(b"\n") + 1          # whole lines only
        self._log_pos += cut
        for ln in chunk[:cut].decode(errors="replace").splitlines():
            if self.SERVING in ln:
                try:
                    self.port = int(ln.rsplit(":", 1)[1].strip().rstrip("/"))
                except ValueError:
                    pass

    def poll(self) -> str | None:
        self._from_log()
        if self.port is None or self.port == self.announced:
            return None
        if not _accepts(self.plan.dashboard_host, self.port):
            return None
        self.announced = self.port
        return self.plan.url_for(self.port)


# ----------------------------------------------------------------------------- status/lab
class LabStatus:
    """The supervisor's heartbeat on ``status/lab``: per-service restarts and liveness, the last crash."""

    def __init__(self, plan: LabPlan, on_status=None):
        self.plan = plan
        self.bus = None
        self.pub = None
        self.last_error = ""
        self.crashes = 0
        self.on_status = on_status            # heartbeats of the services (the dashboard's port)

    def open(self) -> None:
        from services.common.bus import Bus

        c = self.plan.cfg.copy()
        c.update(self.plan.bus_overrides("lab"))
        try:
            self.bus = Bus.from_config(c, "lab")
            self.pub = self.bus.publisher("status/lab")
            if self.on_status is not None:
                self.bus.subscribe("status/dashboard", self.on_status)
        except Exception as e:  # noqa: BLE001 - the lab runs without its heartbeat rather than not at all
            print(f"swingsafe up: status/lab unavailable: {e}", file=sys.stderr)
            self.bus = None

    def poll(self) -> None:
        if self.bus is not None:
            try:
                self.bus.poll(0)
            except Exception:  # noqa: BLE001 - a bad heartbeat must not stop supervision
                pass

    def event(self, ev) -> None:
        if ev.kind == "exit" and ev.name == "gp-train" and ev.returncode == 0:
            return                      # a one-shot that finished, not a crash
        if ev.kind == "exit":
            self.crashes += 1
            self.last_error = ev.describe()
            print(f"swingsafe up: {self.last_error}", file=sys.stderr, flush=True)
        elif ev.kind == "restart_scheduled":
            print(f"swingsafe up: {ev.describe()}", file=sys.stderr, flush=True)

    def publish(self, sup, stopping: bool = False) -> None:
        if self.pub is None:
            return
        from schemas.messages import Status

        st = sup.status()
        counters: dict[str, float] = {"crashes": float(self.crashes)}
        if "gp-train" in st:
            counters["gp_training"] = 1.0 if st.pop("gp-train")["alive"] else 0.0
        for n, s in st.items():
            counters[f"restarts.{n}"] = float(s["restarts"])
            counters[f"alive.{n}"] = 1.0 if s["alive"] else 0.0
        down = [n for n, s in st.items() if not s["alive"]]
        state = "degraded" if down else "ok"
        if stopping:
            state = "stopping"
        try:
            self.pub.put(Status(service="lab", t=0.0, wall_time=time.time(), rate_hz=0.0, lateness_ms=0.0,
                                drops=0, last_error=self.last_error, state=state, counters=counters,
                                pid=os.getpid()))
        except Exception:  # noqa: BLE001
            pass

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None


# ----------------------------------------------------------------------------- run
def run(args, cfg) -> int:
    from services.lab.supervisor import Supervisor

    plan = LabPlan(cfg, args.port, args.services, args.security)
    if not _port_free(plan.router_port):
        raise UserError(f"lab.router_port: port {plan.router_port} on 127.0.0.1 is in use "
                        f"(another `swingsafe up`?); choose another with --set lab.router_port=N")
    if "dashboard" in plan.services and not _port_free(plan.port):
        raise UserError(f"--port: port {plan.port} on 127.0.0.1 is in use; choose another with --port N")

    stop = threading.Event()
    stop_at: list[float] = []

    def on_signal(*_):
        if not stop_at:
            stop_at.append(time.monotonic())
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    dash = DashboardAnnouncer(plan, plan.log_dir / "dashboard.log") if "dashboard" in plan.services else None
    status = LabStatus(plan, on_status=dash.on_status if dash is not None else None)
    sup = Supervisor(plan.specs(), backoff_initial_s=cfg["lab.backoff_initial_s"],
                     backoff_max_s=cfg["lab.backoff_max_s"], stable_after_s=cfg["lab.stable_after_s"],
                     log_dir=plan.log_dir, on_event=status.event)
    try:
        sup.start()
        if not _wait_port(plan.router_port, 10.0):
            raise UserError(f"the embedded router did not start; see {plan.log_dir / 'router.log'}")
        status.open()
        print(f"SwingSafe lab: {len(plan.services)} services on rig {', '.join(plan.rigs)}, router {plan.endpoint} "
              f"(security: {plan.security})", flush=True)
        passcode = (f"  clinician passcode: {plan.passcode}"
                    + ("  (new; kept in " + str(plan.state / "passcode") + ")" if plan.passcode_created else ""))
        if dash is None:
            print(passcode, flush=True)
        else:
            print("  dashboard: starting (its address and the passcode follow once it accepts connections)",
                  flush=True)
        if plan.gp_train:
            print(f"  training the GP model of the default user (first start only, about 30 s) into "
                  f"{plan.gp_model}; the rig starts walking when it is ready", flush=True)
        print(f"  logs: {plan.log_dir}    Ctrl-C stops everything", flush=True)
        hb = 1.0 / cfg["lab.status_hz"]
        next_hb = [time.monotonic()]

        gp_done = [not plan.gp_train]
        next_dash, announced = [0.0], [False]

        def tick():
            if not gp_done[0]:
                c = sup.children["gp-train"]
                if c.proc is None and c.last_returncode is not None:
                    gp_done[0] = True
                    if c.last_returncode == 0 and plan.gp_model.exists():
                        print(f"swingsafe up: GP model ready ({plan.gp_model}); starting the control services",
                              flush=True)
                    else:
                        print(f"swingsafe up: GP training failed (exit {c.last_returncode}); see "
                              f"{plan.log_dir / 'gp-train.log'}; starting without a model", file=sys.stderr,
                              flush=True)
                    for child, service, rig in plan.children():
                        if sup.children[child].spec.deferred:
                            plan.child_config(child, rig)          # now with gp.model_path
                            sup.start_child(child)
            now = time.monotonic()
            if dash is not None and now >= next_dash[0]:
                next_dash[0] = now + 0.1
                status.poll()
                url = dash.poll()
                if url is not None:
                    first = not announced[0]
                    announced[0] = True
                    print(f"  dashboard: {url}" + ("" if first else "  (the restarted dashboard moved)"), flush=True)
                    if first:
                        print(passcode, flush=True)
            if now >= next_hb[0]:
                next_hb[0] = now + hb
                status.publish(sup)

        sup.run(stop.is_set, period_s=0.02, tick=tick, max_s=args.max_s)
    finally:
        t0 = stop_at[0] if stop_at else time.monotonic()
        status.publish(sup, stopping=True)
        status.close()
        budget = cfg["lab.stop_timeout_s"] - (time.monotonic() - t0)
        codes = sup.stop(max(0.3, budget))
        for s, h in old.items():
            signal.signal(s, h)
    took = time.monotonic() - t0
    print(f"SwingSafe lab stopped in {took:.2f} s ({', '.join(f'{n}={c}' for n, c in codes.items())})", flush=True)
    return 0
