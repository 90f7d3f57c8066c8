"""The lab's lifecycle without a lab: the state folder's lock, busy ports, sd_notify, the systemd
unit, compose's grace period, and the test run's own check that nothing outlives it."""
from __future__ import annotations

import configparser
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest
import yaml

from services import cli
from services.common.config import Config
from services.lab import state
from services.lab.announce import sd_notify
from services.lab.child import dies_with_parent
from tests.conftest import ROOT

PY = sys.executable


def _gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and state.pid_alive(pid):
        time.sleep(0.05)
    return not state.pid_alive(pid)


# ---------------------------------------------------------------- one lab per state folder
def test_the_lock_refuses_a_second_holder_and_is_freed_by_its_holders_death(tmp_path):
    folder = tmp_path / "lab"
    holder = subprocess.Popen([PY, "-c", textwrap.dedent(f"""
        import time
        from services.lab.state import LabLock
        lock = LabLock({str(folder)!r}).acquire()
        lock.update(url="http://127.0.0.1:9")
        print("held", flush=True)
        time.sleep(100)
    """)], stdout=subprocess.PIPE, text=True, preexec_fn=dies_with_parent(signal.SIGKILL))
    try:
        assert holder.stdout.readline().strip() == "held"
        assert state.held(folder)
        with pytest.raises(state.Busy) as e:
            state.LabLock(folder).acquire(retry_s=0.2)
        msg = str(e.value)
        assert f"pid {holder.pid}" in msg and "http://127.0.0.1:9" in msg and "\n" not in msg
        holder.kill()                       # a lab that dies without releasing anything
        holder.wait(30)
        assert not state.held(folder)
        lock = state.LabLock(folder).acquire()
        try:
            assert lock.stale.get("pid") == holder.pid, "the dead lab's record is reported as taken over"
            assert state.read_info(folder)["pid"] == os.getpid()
        finally:
            lock.release()
        assert not (folder / state.INFO).exists() and not state.held(folder)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()


def test_a_busy_port_is_named_with_what_holds_it(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([PY, "-m", "services.cli", "up", "--set", f"lab.router_port={port}",
                            "--set", f"lab.state_dir={tmp_path / 'lab'}", "--services", "planning"],
                           capture_output=True, text=True, timeout=60, preexec_fn=dies_with_parent(signal.SIGKILL))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert f"port {port}" in lines[0] and f"pid {os.getpid()}" in lines[0] and "lab.router_port" in lines[0]
    assert not state.held(tmp_path / "lab"), "a refused up releases the state folder"


# ---------------------------------------------------------------- readiness
@pytest.mark.parametrize("abstract", [False, True])
def test_sd_notify_speaks_the_notify_socket_protocol(tmp_path, monkeypatch, abstract):
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        if abstract:
            name = f"swingsafe-test-{os.getpid()}-{time.time_ns()}"
            s.bind("\0" + name)
            monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
        else:
            s.bind(str(tmp_path / "n"))
            monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "n"))
        s.settimeout(5)
        assert sd_notify("READY=1\nSTATUS=running")
        assert s.recv(100) == b"READY=1\nSTATUS=running"
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not sd_notify("READY=1"), "no service manager: nothing sent"


# ---------------------------------------------------------------- deployment
UNIT = ROOT / "deploy" / "swingsafe-lab.service"


def _unit() -> configparser.ConfigParser:
    c = configparser.ConfigParser(strict=True, interpolation=None, delimiters=("=",))
    c.optionxform = str
    c.read_string(UNIT.read_text())
    return c


def test_the_systemd_unit_is_a_notify_service_that_restarts_on_failure_with_its_state_folder():
    u = _unit()
    svc = u["Service"]
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    assert svc["Restart"] == "on-failure" and "2" in svc["RestartPreventExitStatus"].split()
    assert svc["KillMode"] == "mixed" and svc["KillSignal"] == "SIGTERM", "SIGTERM to up only: it stops in order"
    stop_timeout = Config.load(None, [])["lab.stop_timeout_s"]
    assert float(svc["TimeoutStopSec"]) > stop_timeout + 5
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/swingsafe")
    parser, _ = cli.build_parser()
    args = parser.parse_args(argv[1:])
    assert args.command == "up"
    sets = dict(s.split("=", 1) for s in args.sets)
    Config.load(None, args.sets)                      # every key is a real one, every value valid
    state_dir = f"/var/lib/{svc['StateDirectory']}"
    assert sets["lab.state_dir"].startswith(state_dir + "/") and svc["StateDirectoryMode"] == "0700"
    assert sets["recorder.dir"].startswith(state_dir + "/")
    assert u["Install"]["WantedBy"] == "multi-user.target"


def test_the_systemd_unit_passes_systemd_analyze_verify(tmp_path):
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed (the structural test above still runs)")
    # the unit names its install path; verify checks that ExecStart exists, so point it at this tree
    unit = tmp_path / UNIT.name
    unit.write_text(UNIT.read_text().replace("/opt/swingsafe/.venv", str(ROOT / ".venv")))
    assert (ROOT / ".venv" / "bin" / "swingsafe").exists()
    r = subprocess.run([exe, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    ours = [ln for ln in (r.stdout + r.stderr).splitlines() if UNIT.name in ln]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr


def test_compose_gives_the_recorder_time_to_finalise_its_file():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())

    def seconds(v: str) -> float:
        return float(v[:-1]) * (60 if v.endswith("m") else 1) if v[-1] in "sm" else float(v)

    rec = compose["services"]["recorder"]
    # the recorder drains what the bus already delivered (bounded: 2 s, RecorderNode.close), then writes
    # the summary and the index; the other services stop within lab.stop_timeout_s
    assert seconds(rec["stop_grace_period"]) >= 10.0
    assert rec.get("stop_signal", "SIGTERM") == "SIGTERM"
    for name, svc in compose["services"].items():
        if str(svc.get("image", "")).startswith("swingsafe") and "stop_grace_period" in svc:
            assert seconds(svc["stop_grace_period"]) >= Config.load(None, [])["lab.stop_timeout_s"], name


# ---------------------------------------------------------------- the run checks itself
LEAKY = """
import subprocess
def test_leaves_a_process_behind():
    subprocess.Popen(["sleep", "77"], start_new_session=True)
"""
TIDY = """
import subprocess
def test_waits_for_its_process():
    subprocess.run(["sleep", "0.1"], check=True)
"""


def _nested_pytest(tmp_path, source: str) -> subprocess.CompletedProcess:
    f = tmp_path / "test_nested.py"
    f.write_text(source)
    return subprocess.run([PY, "-m", "pytest", "-q", "-p", "tests.conftest", "-p", "no:cacheprovider",
                           "--rootdir", str(tmp_path), str(f)], cwd=str(ROOT), capture_output=True, text=True,
                          timeout=120, preexec_fn=dies_with_parent(signal.SIGKILL))


def test_the_session_fails_when_a_test_leaves_a_process_behind(tmp_path):
    r = _nested_pytest(tmp_path, LEAKY)
    out = r.stdout + r.stderr
    assert r.returncode != 0, out
    assert "outlived them" in out and "sleep 77" in out, out
    from services.lab.ports import _cmdline

    left = [p for p in os.listdir("/proc") if p.isdigit() and state.pid_alive(int(p)) and _cmdline(int(p)) == "sleep 77"]
    assert not left, "the leaked process is killed"


def test_the_session_passes_when_every_process_ended(tmp_path):
    r = _nested_pytest(tmp_path, TIDY)
    assert r.returncode == 0, r.stdout + r.stderr
