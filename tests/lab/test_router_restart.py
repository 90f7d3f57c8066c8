"""Fault: kill the router of a live lab and let the supervisor restart it.

Every service must rejoin by itself (same process, no restart) within 5 s of the router
being back, and the recording must hold the gap and the supervisor's note of the crash.
"""
from __future__ import annotations

import os
import signal
import socket
import time

import pytest

from services.common import mcap_io
from services.lab.supervisor import descendants
from tests.lab.lablive import LiveLab, built_services

pytestmark = [pytest.mark.fault, pytest.mark.integration]


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_router_killed_and_restarted_every_service_rejoins_within_5s(tmp_path, default_gp):
    names = [n for n in built_services() if n != "dashboard"] + (["dashboard"] if "dashboard" in built_services() else [])
    assert "recorder" in names
    rec = tmp_path / "rec" / "router-restart.mcap"
    lab = LiveLab(tmp_path, names, sets=["runtime.heartbeat_hz=10", "lab.status_hz=5", "lab.backoff_initial_s=0.3",
                                        f"lab.gp_model={default_gp['model']}",
                                        "recorder.autostart=true", f"recorder.out={rec}"])
    try:
        lab.connect()
        assert lab.wait_heartbeats(names + ["lab"], 90), "".join(lab.lines)
        pids = {n: lab.status[n]["pid"] for n in names}
        router = [p for p in descendants(lab.proc.pid) if "services.lab.router" in _cmdline(p)]
        assert len(router) == 1
        time.sleep(1.0)
        t_kill = time.monotonic()
        os.kill(router[0], signal.SIGKILL)
        deadline = t_kill + 3
        while time.monotonic() < deadline and _listening(lab.router_port):
            time.sleep(0.01)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not _listening(lab.router_port):
            time.sleep(0.01)
        t_up = time.monotonic()
        assert _listening(lab.router_port), "the supervisor did not bring the router back"
        n_up = dict(lab.status_n)
        rejoin: dict[str, float] = {}
        for n in names:
            hb = lab.heartbeat_after(n, n_up.get(n, 0), timeout_s=8.0)
            if hb is not None:
                rejoin[n] = time.monotonic() - t_up
        assert set(rejoin) == set(names), f"never rejoined: {set(names) - set(rejoin)}"
        slow = {n: round(s, 2) for n, s in rejoin.items() if s > 5.0}
        assert not slow, f"rejoined later than 5 s after the router came back: {slow}"
        for n in names:
            assert lab.status[n]["pid"] == pids[n], f"{n} was restarted instead of reconnecting"
        lab_st = lab.heartbeat_after("lab", lab.status_n.get("lab", 0), 5.0)
        assert lab_st is not None
        assert lab_st["counters"]["restarts.router"] == 1
        assert all(lab_st["counters"][f"restarts.{n}"] == 0 for n in names)
        outage = t_up - t_kill
        print(f"router outage {outage:.2f} s; rejoin after router back: "
              + ", ".join(f"{n} {s:.2f} s" for n, s in sorted(rejoin.items())))
    finally:
        rc = lab.close()
    assert rc == 0
    # the recording: the supervisor's note of the crash, and the gap in every heartbeat stream
    assert rec.exists(), lab.log("recorder")
    notes, beats = [], []
    for _rig, topic, msg, lt in mcap_io.read_messages(rec, topics=["status/lab", "status/planning"], decode=False):
        if topic == "status/lab":
            notes.append(msg)
        else:
            beats.append(lt)
    assert any(b"router (pid" in m and b"SIGKILL" in m for m in notes), "no note of the router crash recorded"
    gaps = [(b - a) / 1e9 for a, b in zip(beats, beats[1:])]
    assert gaps and max(gaps) >= 0.5 * outage, (max(gaps) if gaps else None, outage)
