"""Helpers for tests against the lab configuration: a provisioned secrets dir, the lab router
process on a loopback TLS port, and zenoh client sessions with a given identity."""
from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from pathlib import Path

import zenoh

from services.lab.provision import provision
from tests.conftest import Proc, free_port, wait_port


class LabRouter:
    def __init__(self, tmp: Path, mtls: bool = False):
        self.port = free_port()
        self.secrets = provision(tmp / "secrets", router=f"tls/localhost:{self.port}",
                                 listen=f"tls/127.0.0.1:{self.port}", mtls=mtls)
        self.dir: Path = self.secrets["dir"]
        self.proc: Proc | None = None

    def start(self) -> "LabRouter":
        self.proc = Proc([sys.executable, "-m", "services.lab.router",
                          "--config", str(self.dir / "zenoh-lab-router.json5")])
        wait_port(self.port, timeout=15)
        return self

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.stop()
            self.proc = None

    def client_config(self, user: str, password: str | None = "__rendered__", timeout_ms: int = 3000,
                      drop_auth: bool = False) -> zenoh.Config:
        c = zenoh.Config.from_file(str(self.dir / f"zenoh-lab-client-{user}.json5"))
        c.insert_json5("connect/timeout_ms", str(timeout_ms))
        c.insert_json5("connect/exit_on_failure", "true")
        if drop_auth:
            c.insert_json5("transport/auth/usrpwd", '{"user": null, "password": null}')
        elif password != "__rendered__":
            c.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
        return c

    @contextmanager
    def session(self, user: str, **kw):
        s = zenoh.open(self.client_config(user, **kw))
        try:
            yield s
        finally:
            s.close()
