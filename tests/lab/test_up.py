"""`swingsafe up` as a real process: router, supervised children, status/lab, clean stop."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgspec
import pytest
import zenoh

from schemas.messages import Status
from services.lab.child import dies_with_parent
from services.lab.supervisor import descendants
from tests.conftest import free_port

pytestmark = pytest.mark.integration


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except OSError:
        return False


@pytest.fixture
def up(tmp_path):
    rport, dport = free_port(), free_port()
    env = dict(os.environ)
    env.pop("SWINGSAFE_LAB_SECRET", None)
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--port", str(dport),
                          "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={tmp_path / 'lab'}",
                          "--set", "lab.backoff_initial_s=0.2", "--set", "lab.status_hz=5",
                          "--services", "planning,recorder", "--max-s", "400"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                         start_new_session=True,
                         preexec_fn=dies_with_parent(signal.SIGTERM))
    try:
        yield p, rport, tmp_path / "lab"
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _lab_status(rport: int, want, timeout_s: float = 60.0) -> Status | None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{rport}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "60000")     # the router may be restarting
    conf.insert_json5("connect/exit_on_failure", "true")
    got: list[Status] = []
    dec = msgspec.json.Decoder(Status)
    s = zenoh.open(conf)
    try:
        sub = s.declare_subscriber("swingsafe/sim0/status/lab", lambda smp: got.append(dec.decode(smp.payload.to_bytes())))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if got and want(got[-1]):
                return got[-1]
            time.sleep(0.05)
        sub.undeclare()
    finally:
        s.close()
    return got[-1] if got else None


def test_up_prints_url_and_passcode_publishes_status_restarts_and_stops_clean(up):
    p, rport, state = up
    lines = []
    deadline = time.monotonic() + 120               # generous: imports alone take seconds on a loaded machine
    while time.monotonic() < deadline and not any("Ctrl-C" in ln for ln in lines) and p.poll() is None:
        lines.append(p.stdout.readline())
    text = "".join(lines)
    assert "dashboard: http://127.0.0.1:" not in text   # no dashboard asked for
    passcode = (state / "passcode").read_text().strip()
    assert f"clinician passcode: {passcode}" in text
    assert oct((state / "passcode").stat().st_mode & 0o777) == "0o600"
    assert oct((state / "lab-secret").stat().st_mode & 0o777) == "0o600"
    assert (state / ".gitignore").read_text().splitlines()[-1] == "*"

    st = _lab_status(rport, lambda s: s.counters.get("alive.router") == 1.0)
    assert st is not None and st.service == "lab" and st.counters["alive.router"] == 1.0
    assert {"restarts.planning", "restarts.recorder", "alive.planning"} <= set(st.counters)

    kids = [k for k in descendants(p.pid) if _alive(k)]
    router = [k for k in kids if "services.lab.router" in _cmdline(k)]
    assert len(router) == 1
    # a crash is restarted and shows on status/lab
    os.kill(router[0], signal.SIGKILL)
    st = _lab_status(rport, lambda s: s.counters.get("restarts.router", 0) >= 1 and s.counters["alive.router"] == 1.0,
                     timeout_s=90)
    assert st is not None and st.counters["restarts.router"] >= 1, st
    assert "router" in st.last_error or st.counters["crashes"] >= 1

    before = [k for k in descendants(p.pid) if _alive(k)]
    assert before
    os.kill(p.pid, signal.SIGINT)
    rc = p.wait(60)
    out = p.stdout.read()
    assert rc == 0, out
    # lab.stop_timeout_s = 3 s from the signal to the last child reaped, as up measured it (the interpreter's
    # own exit afterwards is not the lab's stop, and on a loaded machine takes what it takes)
    took = float(out.split("SwingSafe lab stopped in", 1)[1].split()[0])
    assert took < 3.0, out
    left = [k for k in before if _alive(k)]
    deadline = time.monotonic() + 10        # SIGKILLed processes vanish as soon as the kernel runs them
    while left and time.monotonic() < deadline:
        time.sleep(0.05)
        left = [k for k in left if _alive(k)]
    assert not left, "processes left behind"


def test_up_refuses_a_busy_router_port(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "services.cli", "up", "--set", f"lab.router_port={port}",
                            "--set", f"lab.state_dir={tmp_path}", "--services", "planning"],
                           capture_output=True, text=True, timeout=30)
    assert r.returncode == 2
    assert "lab.router_port" in r.stderr and "in use" in r.stderr and "Traceback" not in r.stderr


def test_up_with_the_lab_configuration_serves_only_authenticated_tls_clients(tmp_path):
    """`up --security lab`: the embedded router runs deploy/zenoh-lab-router.json5 (rendered)."""
    rport = free_port()
    state = tmp_path / "lab"
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--security", "lab",
                          "--set", f"lab.router_port={rport}", "--set", f"lab.state_dir={state}",
                          "--set", "lab.status_hz=5", "--services", "recorder", "--max-s", "400"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                         preexec_fn=dies_with_parent(signal.SIGTERM))
    try:
        deadline = time.monotonic() + 120
        out = []
        while time.monotonic() < deadline and not any("Ctrl-C" in ln for ln in out):
            ln = p.stdout.readline()
            if not ln:
                break
            out.append(ln)
        assert any(f"tls/localhost:{rport}" in ln for ln in out), "".join(out)
        # plain tcp is not served
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{rport}"]))
        conf.insert_json5("connect/timeout_ms", "1500")
        conf.insert_json5("connect/exit_on_failure", "true")
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()
        # the recorder's rendered identity sees the supervisor's heartbeat through the ACL
        got: list[Status] = []
        dec = msgspec.json.Decoder(Status)
        c = zenoh.Config.from_file(str(state / "secrets" / "zenoh-lab-client-recorder.json5"))
        c.insert_json5("connect/timeout_ms", "60000")
        c.insert_json5("connect/exit_on_failure", "true")
        s = zenoh.open(c)
        try:
            sub = s.declare_subscriber("swingsafe/sim0/status/lab", lambda smp: got.append(dec.decode(smp.payload.to_bytes())))
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not got:
                time.sleep(0.05)
            sub.undeclare()
        finally:
            s.close()
        assert got and got[-1].service == "lab" and got[-1].counters["alive.router"] == 1.0
        os.kill(p.pid, signal.SIGTERM)
        assert p.wait(60) == 0
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_first_start_trains_the_default_gp_before_the_control_services(default_gp):
    out = default_gp["output"]
    assert "training the GP model of the default user" in out, out
    # ~30 s alone; how long it takes on a shared machine decides nothing (the fixture waits generously)
    assert default_gp["ready_s"] is not None, out + default_gp["prediction_log"][-2000:]
    assert default_gp["model"].exists()
    from services.prediction import model_file

    model_file.load(default_gp["model"])                 # a model the prediction service can load
    log = default_gp["prediction_log"]
    assert log.count("--- ") == 1, "prediction starts once, after the model is ready"
    assert "GP model ready" in out and out.index("GP model ready") < len(out)
    from services.common.config import read_toml

    assert read_toml(default_gp["model"].parent / "run" / "prediction.toml")["gp.model_path"] == str(default_gp["model"])
    assert default_gp["rc"] == 0


def test_two_rigs_run_the_control_services_once_per_rig(tmp_path):
    """`lab.rigs = "sim0,sim1"`: per-rig services twice, the recorder once for both rigs."""
    from services.common.config import Config, read_toml
    from services.lab.up_cmd import LabPlan

    cfg = Config.load(None, ["lab.rigs=sim0,sim1", f"lab.state_dir={tmp_path}"])
    plan = LabPlan(cfg, services="planning,recorder,dashboard")
    specs = {s.name: s for s in plan.specs()}
    assert set(specs) == {"router", "planning", "planning@sim1", "recorder", "dashboard"}
    conf = lambda name: read_toml(specs[name].argv[specs[name].argv.index("--config") + 1])  # noqa: E731
    assert conf("planning")["bus.rig"] == "sim0" and conf("planning@sim1")["bus.rig"] == "sim1"
    assert conf("planning@sim1")["rig.seed"] != conf("planning")["rig.seed"]
    assert conf("recorder")["recorder.all_rigs"] is True
    assert conf("dashboard")["dashboard.rigs"] == "sim0,sim1"
    assert conf("dashboard")["dashboard.passcode"] == plan.passcode and conf("planning")["dashboard.passcode"] == ""
    assert all(c["bus.mode"] == "client" for c in map(conf, ("planning", "recorder")))


# ---------------------------------------------------------------- the dashboard's address
def _answer_http(srv) -> None:
    conn, _ = srv.accept()
    with conn:
        conn.recv(1024)
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 0\r\n\r\n")


def _connects(host: str, port: int) -> bool:
    import socket

    try:
        with socket.create_connection((host, port), timeout=5):
            return True
    except OSError:
        return False


def test_dashboard_address_is_the_real_port_once_it_accepts(tmp_path):
    """The announcer reads the port the dashboard took (heartbeat, or its log), waits until it accepts."""
    import socket

    from services.common.config import Config
    from services.lab.up_cmd import DashboardAnnouncer, LabPlan

    plan = LabPlan(Config.load(None, [f"lab.state_dir={tmp_path / 'lab'}"]), port=free_port(),
                   services="dashboard")
    log = tmp_path / "dashboard.log"
    log.write_text("dashboard: serving on http://127.0.0.1:1\n")        # an earlier run's line
    ann = DashboardAnnouncer(plan, log)
    assert ann.poll() is None, "nothing reported yet: the earlier run's line is not this run's"
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        real = srv.getsockname()[1]
        assert real != plan.port
        ann.on_status(Status(service="dashboard", t=None, wall_time=time.time(), rate_hz=0.0, lateness_ms=0.0,
                             drops=0, last_error="", state="ok", counters={"port": float(real)}, pid=1))
        assert ann.poll() is None, "bound but not listening: not announced"
        srv.listen()
        answer = threading.Thread(target=_answer_http, args=(srv,), daemon=True)
        answer.start()
        assert ann.poll() == f"http://127.0.0.1:{real}"
        assert ann.poll() is None, "once"
        answer.join(10)
    with socket.socket() as srv2:
        srv2.bind(("127.0.0.1", 0))
        srv2.listen()
        moved = srv2.getsockname()[1]
        with open(log, "a") as f:                  # a restarted dashboard, seen in its log only
            f.write(f"dashboard: serving on http://127.0.0.1:{moved}\n")
        answer = threading.Thread(target=_answer_http, args=(srv2,), daemon=True)
        answer.start()
        assert ann.poll() == f"http://127.0.0.1:{moved}"
        answer.join(10)


def test_up_prints_the_dashboard_url_and_passcode_once_it_listens_on_the_port_it_took(tmp_path):
    """The asked-for port is taken (on ::1, so up's own check passes and only the dashboard trips on it):
    up prints the port the dashboard really took, when it accepts connections, then the passcode."""
    import socket

    rport = free_port()
    env = dict(os.environ)
    env.pop("SWINGSAFE_LAB_SECRET", None)
    with socket.socket(socket.AF_INET6) as busy:
        busy.bind(("::1", 0))
        busy.listen()
        asked = busy.getsockname()[1]
        p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--port", str(asked),
                              "--set", "dashboard.host=::1", "--set", f"lab.router_port={rport}",
                              "--set", f"lab.state_dir={tmp_path / 'lab'}", "--services", "dashboard",
                              "--max-s", "240"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=env, start_new_session=True,
                         preexec_fn=dies_with_parent(signal.SIGTERM))
        try:
            lines, url, reachable = [], None, None
            deadline = time.monotonic() + 180          # generous: the dashboard starts slowly on a loaded machine
            while time.monotonic() < deadline and p.poll() is None:
                ln = p.stdout.readline()
                lines.append(ln)
                if url is None and "dashboard: http" in ln:
                    url = ln.split("dashboard:", 1)[1].strip()
                    port = int(url.rsplit(":", 1)[1])
                    reachable = _connects("::1", port)  # at once, as a clinician would
                if "clinician passcode:" in ln:
                    break
            text = "".join(lines)
            assert url is not None, text
            assert reachable, f"{url} printed before it accepted connections"
            assert url.startswith("http://[::1]:") and port != asked, (url, asked)
            passcode = (tmp_path / "lab" / "passcode").read_text().strip()
            assert f"clinician passcode: {passcode}" in text
            assert text.index("dashboard: http") < text.index("clinician passcode"), text
            os.kill(p.pid, signal.SIGINT)
            assert p.wait(60) == 0
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
