"""A live lab for fault tests: `swingsafe up` as a process, and an observer session on its router."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import zenoh

from schemas import topics
from services.common import service_cmd
from services.common.errors import UserError
from services.lab.child import dies_with_parent
from tests.conftest import free_port


def built_services() -> list[str]:
    out = []
    for name in topics.SERVICES:
        try:
            service_cmd.node_class(name)
        except UserError:
            continue
        out.append(name)
    return out


class LiveLab:
    def __init__(self, tmp: Path, services: list[str], sets: list[str] = (), security: str = "none"):
        self.router_port = free_port()
        self.dash_port = free_port()
        self.state = tmp / "lab"
        self.services = services
        args = [sys.executable, "-m", "services.cli", "up", "--port", str(self.dash_port),
                "--security", security, "--services", ",".join(services), "--max-s", "240",
                "--set", f"lab.router_port={self.router_port}", "--set", f"lab.state_dir={self.state}",
                "--set", f"recorder.dir={tmp / 'rec'}", "--set", f"dashboard.recordings_dir={tmp / 'rec'}"]
        for s in sets:
            args += ["--set", s]
        env = dict(os.environ)
        env.pop("SWINGSAFE_LAB_SECRET", None)
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=env, start_new_session=True, cwd=str(tmp),
                                     preexec_fn=dies_with_parent(signal.SIGTERM))
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.session: zenoh.Session | None = None
        self.status: dict[str, dict] = {}      # newest heartbeat per service, leniently decoded
        self.status_n: dict[str, int] = {}
        self._lock = threading.Lock()

    def _read(self) -> None:
        for ln in self.proc.stdout:
            self.lines.append(ln)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.router_port}"

    def connect(self, timeout_s: float = 20.0) -> zenoh.Session:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
        conf.insert_json5("connect/exit_on_failure", "true")
        # the observer must rejoin a restarted router at once, or it would time the services by itself
        conf.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 1.5}')
        self.session = zenoh.open(conf)

        def on_status(smp) -> None:
            try:
                d = msgspec.json.decode(smp.payload.to_bytes())
            except msgspec.DecodeError:
                return
            if isinstance(d, dict) and isinstance(d.get("service"), str):
                with self._lock:
                    self.status[d["service"]] = d
                    self.status_n[d["service"]] = self.status_n.get(d["service"], 0) + 1

        self._status_sub = self.session.declare_subscriber("swingsafe/sim0/status/*", on_status)
        return self.session

    def crashed(self) -> list[str]:
        """Services the supervisor has had to restart (from status/lab)."""
        with self._lock:
            c = (self.status.get("lab") or {}).get("counters") or {}
        return [k.split(".", 1)[1] for k, v in c.items() if k.startswith("restarts.") and v > 0]

    def wait_heartbeats(self, names, timeout_s: float = 60.0) -> bool:
        """Every service beating; raises at once, with its log, if one crashes meanwhile."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if all(n in self.status for n in names):
                    return True
            bad = [n for n in self.crashed() if n != "router"]
            if bad:
                raise AssertionError(f"{bad[0]} crashed at start:\n{self.log(bad[0])}")
            if self.proc.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def heartbeat_after(self, name: str, n0: int, timeout_s: float = 10.0) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self.status_n.get(name, 0) > n0:
                    return self.status[name]
            time.sleep(0.02)
        return None

    def log(self, name: str) -> str:
        p = self.state / "logs" / f"{name}.log"
        return p.read_text()[-3000:] if p.exists() else ""

    def close(self) -> int | None:
        if self.session is not None:
            try:
                self._status_sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self.session.close()
            self.session = None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return self.proc.returncode
