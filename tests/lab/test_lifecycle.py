"""Against real labs: nothing a command or LabChild starts outlives it, however it ends; one lab per
state folder; `status` and `stop` from another process."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from services.common import mcap_io
from services.lab import state
from services.lab.child import LabChild, dies_with_parent
from services.lab.ports import _cmdline
from services.lab.supervisor import descendants
from tests.conftest import ROOT, free_port

pytestmark = pytest.mark.integration

PY = sys.executable
GONE_WITHIN_S = 5.0


def _left(pids, timeout_s: float = GONE_WITHIN_S, what: str = "") -> dict[int, str]:
    """Of ``pids``, those still running ``timeout_s`` after now, with their command lines."""
    t0 = time.monotonic()
    while time.monotonic() < t0 + timeout_s and any(state.pid_alive(p) for p in pids):
        time.sleep(0.05)
    left = {p: _cmdline(p) for p in pids if state.pid_alive(p)}
    if what and not left:
        print(f"{what}: {len(pids)} processes gone in {time.monotonic() - t0:.2f} s")
    return left


def _until(cond, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    return cond()


def _recording(rec_dir: Path) -> Path:
    files = sorted(rec_dir.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def _swingsafe(*args, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "services.cli", *args], capture_output=True, text=True, timeout=timeout,
                          preexec_fn=dies_with_parent(signal.SIGKILL))


def test_one_lab_per_state_folder_status_and_stop_from_another_process(tmp_path):
    folder, rec = tmp_path / "lab", tmp_path / "rec"
    folder.mkdir()
    (folder / state.INFO).write_text(json.dumps({"pid": 999999999, "url": "http://127.0.0.1:1"}))  # a dead lab's
    lab = LabChild(folder, services="planning,recorder,dashboard", port=free_port(), router_port=free_port(),
                   sets=[f"recorder.dir={rec}", "recorder.autostart=true", "lab.status_hz=5"], cwd=tmp_path,
                   ready_timeout_s=240)
    with lab:
        assert lab.url.startswith("http://127.0.0.1:"), lab.output()
        assert "took over" in lab.output() and "pid 999999999" in lab.output()
        info = state.read_info(folder)
        assert info["pid"] == lab.pid and set(info["children"]) == {"router", "planning", "recorder", "dashboard"}
        pids = [lab.pid, *descendants(lab.pid)]

        second = _swingsafe("up", "--set", f"lab.state_dir={folder}", "--set", f"lab.router_port={free_port()}",
                            "--services", "planning")
        assert second.returncode == 2
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and f"pid {lab.pid}" in lines[0] and lab.url in lines[0], second.stderr
        assert state.read_info(folder)["pid"] == lab.pid, "the refused up changed nothing"

        def beating():
            r = _swingsafe("status", "--json", "--set", f"lab.state_dir={folder}")
            s = json.loads(r.stdout)
            svc = s.get("services", {})
            ok = r.returncode == 0 and all((svc.get(n) or {}).get("heartbeat_age_s") is not None
                                           for n in ("planning", "recorder", "dashboard"))
            return s if ok and (s.get("recorder") or {}).get("path") else None

        s = _until(beating, 120)
        assert s, lab.output()
        assert s["running"] and s["pid"] == lab.pid and s["url"] == lab.url and s["lab_state"] in ("ok", "degraded")
        for n in ("planning", "recorder", "dashboard"):
            v = s["services"][n]
            assert v["pid"] == info["children"][n] and v["alive"] and v["rate_hz"] is not None
            assert 0 <= v["heartbeat_age_s"] < 5.0, v
        assert s["services"]["router"]["pid"] == info["children"]["router"]
        assert s["recorder"]["recording"] and s["recorder"]["path"].startswith(str(rec))
        text = _swingsafe("status", "--set", f"lab.state_dir={folder}")
        assert text.returncode == 0 and lab.url in text.stdout and "planning" in text.stdout, text.stdout
        print(text.stdout)

        t0 = time.monotonic()
        r = _swingsafe("stop", "--set", f"lab.state_dir={folder}")
        took = time.monotonic() - t0
        assert r.returncode == 0 and f"pid {lab.pid}" in r.stdout and "stopped" in r.stdout, r.stdout + r.stderr
        assert lab.proc.wait(10) == 0, lab.output()
        assert not _left(pids, what="stop"), "processes left behind"
        print(f"stop from another process: {took:.2f} s")
    assert "SwingSafe lab stopped in" in lab.output()
    assert mcap_io.summary_ok(_recording(rec)), "the recorder's file is complete"
    assert not state.held(folder) and not (folder / state.INFO).exists()
    r = _swingsafe("status", "--set", f"lab.state_dir={folder}")
    assert r.returncode == 3 and "no lab running" in r.stdout


PARENT = """
import json, signal, sys, time
from services.lab.child import LabChild
# a terminal's process: SIGHUP at its default (a runner started under nohup would hand down SIG_IGN,
# which LabChild rightly leaves alone)
signal.signal(signal.SIGHUP, signal.SIG_DFL)
folder, rec, rport = sys.argv[1:4]
with LabChild(folder, services="planning,recorder", router_port=int(rport), ready_timeout_s=240,
              sets=[f"recorder.dir={rec}", "recorder.autostart=true"]) as lab:
    print(json.dumps({"pid": lab.pid, "children": lab.info["children"]}), flush=True)
    time.sleep(600)
"""


@pytest.mark.parametrize("sig,times", [(signal.SIGTERM, 1), (signal.SIGHUP, 1), (signal.SIGKILL, 1), (signal.SIGTERM, 2)],
                         ids=["SIGTERM", "SIGHUP", "SIGKILL", "SIGTERM-twice"])
def test_a_lab_child_ends_with_its_parent_and_its_recording_is_complete(tmp_path, sig, times):
    """A process running a LabChild (as `experiment --live` does) is signalled: the lab is gone within 5 s.
    A second SIGTERM during the stop (an impatient operator, a supervisor's escalation) is held until the
    lab is stopped: it does not cut the recorder's finalisation short."""
    rec = tmp_path / "rec"
    parent = subprocess.Popen([PY, "-c", PARENT, str(tmp_path / "lab"), str(rec), str(free_port())],
                              stdout=subprocess.PIPE, text=True, cwd=str(ROOT), start_new_session=True,
                              preexec_fn=dies_with_parent(signal.SIGKILL))
    try:
        ln = parent.stdout.readline()
        assert ln, f"the parent ended: {parent.wait(30)}\n{(tmp_path / 'lab' / 'logs' / 'up.log').read_text()}"
        got = json.loads(ln)
        assert set(got["children"]) == {"router", "planning", "recorder"}
        # the recorder has opened its file: what is finalised below is a real recording
        assert _until(lambda: list(rec.glob("*.mcap")), 60)
        pids = [got["pid"], *descendants(got["pid"])]
        assert set(got["children"].values()) <= set(pids)
        os.kill(parent.pid, sig)
        if times == 2:
            time.sleep(0.2)
            os.kill(parent.pid, sig)
        left = _left(pids, what=f"LabChild's parent, {sig.name} x{times}")
        assert not left, f"{sig.name} of the parent left {left}"
        assert parent.wait(10) == (-signal.SIGKILL if sig == signal.SIGKILL else 128 + sig)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
    assert _until(lambda: mcap_io.summary_ok(_recording(rec)), 10), "the recorder's file is complete"


def _kill_command(args, cwd: Path, sig, want, env=None, ready=lambda: True) -> None:
    """Run ``swingsafe ARGS`` until processes matching every one of ``want`` run below it (and
    ``ready()``), signal it, and assert that it and everything below it are gone within 5 s."""
    e = dict(os.environ if env is None else env)
    e.pop("SWINGSAFE_LAB_SECRET", None)
    cmd = subprocess.Popen([PY, "-m", "services.cli", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           env=e, cwd=str(cwd), start_new_session=True, preexec_fn=dies_with_parent(signal.SIGKILL))
    try:
        def running():
            kids = [_cmdline(p) for p in descendants(cmd.pid)]
            return all(any(w in c for c in kids) for w in want) and ready()

        assert _until(running, 240), f"swingsafe {args[0]}'s lab did not come up"
        time.sleep(2.0)                        # its helpers have connected and the lab runs
        pids = [cmd.pid, *descendants(cmd.pid)]
        os.kill(cmd.pid, sig)
        left = _left(pids, what=f"{args[0]}, {sig.name}")
        assert not left, f"{sig.name} of swingsafe {args[0]} left {left}"
        assert cmd.wait(10) == (-signal.SIGKILL if sig == signal.SIGKILL else 128 + sig)
    finally:
        if cmd.poll() is None:
            os.killpg(cmd.pid, signal.SIGKILL)
            cmd.wait()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=lambda s: s.name)
def test_bench_killed_leaves_no_process(tmp_path, default_gp, sig):
    """`swingsafe bench --only lab` (a live lab, a tap and a watch) is killed mid-run."""
    assert default_gp["model"].exists(), default_gp["output"]
    (tmp_path / "recordings" / ".lab").mkdir(parents=True)
    (tmp_path / "recordings" / ".lab" / "gp-default.json").symlink_to(default_gp["model"])   # bench's cached model
    _kill_command(["bench", "--only", "lab", "--quick", "--json"], tmp_path, sig,
                  ("service acquisition", "service planning", "bench.bench_lab --tap", "bench.bench_lab --watch"),
                  env=dict(os.environ, SWINGSAFE_BENCH_LAB_S="600"))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=lambda s: s.name)
def test_experiment_live_killed_leaves_no_process_and_a_complete_recording(tmp_path, sig):
    """`swingsafe experiment --live` (LabChild) is killed during its training walk."""
    out = tmp_path / "exp"
    _kill_command(["experiment", "--live", "--train-minutes", "10", "--minutes", "1", "--out", str(out)], tmp_path,
                  sig, ("services.cli up", "service acquisition", "service recorder"),
                  ready=(out / "training.mcap").exists)
    assert _until(lambda: mcap_io.summary_ok(out / "training.mcap"), 10), "the recorder's file is complete"
