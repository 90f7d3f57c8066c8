"""What ``swingsafe up`` starts, worked out before anything starts: :class:`LabPlan`.

The state folder's files (passcode, lab secret, secrets of ``--security lab``), the children
(router, per-rig services, first-start GP training), each child's configuration and priority.
"""
from __future__ import annotations

import os
import secrets
import sys
from pathlib import Path

from services.common.config import Config, to_toml
from services.common.errors import UserError
from services.lab.state import private_dir, read_or_make, write_private

SECRET_ENV = "SWINGSAFE_LAB_SECRET"
PER_RIG = ("acquisition", "estimation", "prediction", "planning")   # one per rig; recorder, dashboard: one


def _new_passcode() -> str:
    try:
        from web.auth import new_passcode

        return new_passcode()
    except ImportError:
        return secrets.token_urlsafe(9)


class LabPlan:
    """Everything ``up`` will start, worked out before anything starts (testable without running it)."""

    def __init__(self, cfg: Config, port: int | None = None, services: str | None = None,
                 security: str | None = None):
        from schemas import topics

        self.cfg = cfg
        self.state = private_dir(Path(cfg["lab.state_dir"]).resolve())
        ignore = self.state / ".gitignore"
        if not ignore.exists():          # secrets, logs and models live here: never commit them
            ignore.write_text("# written by `swingsafe up`: the lab's secrets, logs and models\n*\n")
        self.run_dir = private_dir(self.state / "run")
        self.log_dir = private_dir(self.state / "logs")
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
            self.lab_secret, self.secret_created = read_or_make(self.state / "lab-secret", lambda: secrets.token_hex(32))
        if cfg["dashboard.passcode"]:
            self.passcode, self.passcode_created = cfg["dashboard.passcode"], False
        else:
            self.passcode, self.passcode_created = read_or_make(self.state / "passcode", _new_passcode)
        self.gp_model, self.gp_train = self._gp_model()
        self.join = str(cfg["lab.join"]).strip()
        self.acquisition_python = str(cfg["lab.acquisition_python"]).strip()
        if self.acquisition_python and not Path(self.acquisition_python).exists():
            raise UserError(f"lab.acquisition_python: {self.acquisition_python!r} does not exist "
                            f"(the leg's environment: `make venv-osl` builds .venv-osl)")
        if ("acquisition" in self.services and "acquisition.source" in cfg._reg and cfg["acquisition.source"] == "osl"
                and not self.acquisition_python):
            import importlib.util

            if importlib.util.find_spec("opensourceleg") is None:
                raise UserError("acquisition.source = osl needs the leg's environment: run up from .venv-osl, or set "
                                "lab.acquisition_python=.venv-osl/bin/python (`make venv-osl` builds it)")
        self.router_listen = str(cfg["lab.router_listen"]).strip()
        if self.join:
            if self.security == "lab":
                raise UserError("lab.join: joining a router with --security lab needs that lab's client "
                                "configuration as bus.config_file; use --security none and bus.config_file")
            # the other lab's router: no router here, every child its client (the user's bus.config_file kept)
            self.secrets_dir = None
            self.endpoint = self.join
        elif self.security == "lab":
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
        if self.join:
            return {"bus.mode": "client", "bus.connect": self.join}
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
        write_private(path, to_toml(values))
        return path

    def env(self, service: str | None = None) -> dict[str, str]:
        """A child's environment: the state folder, and only the secret it needs (least privilege,
        deploy/SECURITY.md): the dashboard signs for every service, so it holds the lab secret; a
        service holds its own derived request key; the router and the GP training hold neither."""
        from services.common.auth import SECRET_FILE_ENV, SERVICE_KEY_ENV, SERVICE_KEY_FILE_ENV, STATE_ENV, service_key

        e = dict(os.environ)
        e.pop("NOTIFY_SOCKET", None)      # readiness is up's to tell, not a child's
        for k in (SECRET_ENV, SECRET_FILE_ENV, SERVICE_KEY_ENV, SERVICE_KEY_FILE_ENV):
            e.pop(k, None)
        e[STATE_ENV] = str(self.state)
        if self.join and service is not None and os.environ.get(SERVICE_KEY_FILE_ENV):
            # joining another lab: its key for this service, copied from there (this up's secret is not that lab's)
            e[SERVICE_KEY_FILE_ENV] = os.environ[SERVICE_KEY_FILE_ENV]
        elif service == "dashboard":
            e[SECRET_ENV] = self.lab_secret
        elif service is not None:
            e[SERVICE_KEY_ENV] = service_key(self.lab_secret.encode(), service).hex()
        e.setdefault("PYTHONUNBUFFERED", "1")
        return e

    def priority(self, name: str):
        from services.lab import priority

        return priority.for_service(name, self.cfg)

    def specs(self):
        from services.lab.supervisor import ChildSpec

        def spec(name: str, argv: list[str], service: str | None = None, **kw) -> ChildSpec:
            return ChildSpec(name, argv, env=self.env(service), priority=self.priority(name), **kw)

        router = [sys.executable, "-m", "services.lab.router"]
        if self.security == "lab":
            router += ["--config", str(self.secrets_dir / "zenoh-lab-router.json5")]
        else:
            router += ["--listen", self.router_listen or self.endpoint]
        out = [] if self.join else [spec("router", router, stop_stage=1)]
        if self.gp_train:
            out.append(spec("gp-train", [sys.executable, "-m", "services.lab.train_default",
                                         "--out", str(self.gp_model),
                                         "--config", str(self.child_config("gp-train"))], restart=False))
        for child, service, rig in self.children():
            # the first start trains the GP model before the control loop runs, with the CPU to itself
            py = self.acquisition_python if service == "acquisition" and self.acquisition_python else sys.executable
            out.append(spec(child, [py, "-m", "services.cli", "service", service,
                                    "--config", str(self.child_config(child, rig))], service=service,
                            deferred=self.gp_train and service in PER_RIG))
        return out
