"""Issue 25: the recorder and the disk — refuse to start below ``recorder.min_free_gb``, warn from
min_free_gb / 0.8 down, stop and finalise when the free space falls below the minimum, and a recording
cut by a full disk recoverable with ``swingsafe recover``.  On a real 8 MB tmpfs (root, as here and in
CI), and the thresholds with a fake disk_usage in a unit test."""
from __future__ import annotations

import os
import shutil
import subprocess
from collections import namedtuple
from pathlib import Path

import pytest

from services.cli import main
from services.common import mcap_io
from services.common.config import Config
from services.common.lockstep import LocalBus, build_nodes
from services.recorder import sessions
from services.recorder.node import RecorderNode

Usage = namedtuple("Usage", "total used free")


def _node(folder: Path, min_free_gb: float):
    c = Config()
    c.set("recorder.dir", str(folder))
    c.set("recorder.min_free_gb", min_free_gb)
    bus = LocalBus("sim0")
    (node,) = build_nodes([RecorderNode], c, bus)
    return bus, node


def _fill(bus, node, limit: int = 400):
    """Incompressible 64 kB payloads, a heartbeat after each, until the recorder stops; returns how many."""
    pub = bus.publisher("sensors/noise")
    for i in range(limit):
        pub.put(b'{"t": %d, "x": "%s"}' % (i, os.urandom(32 * 1024).hex().encode()))
        bus.drain()
        node.counters()
        if node.writer is None:
            return i + 1
    raise AssertionError("the recorder never stopped")


def test_thresholds_with_a_fake_disk(tmp_path, monkeypatch):
    free = {"gb": 10.0}
    monkeypatch.setattr(shutil, "disk_usage", lambda d: Usage(100e9, 0, free["gb"] * 1e9))
    bus, node = _node(tmp_path, 2.0)
    assert node.check_disk(tmp_path) == "" and node.warning == ""
    free["gb"] = 2.4                                     # below 2 / 0.8 = 2.5 GB: warn, still records
    assert node.check_disk(tmp_path) == "" and "below 2.5 GB" in node.warning
    assert node.start("s") and node.writer is not None
    free["gb"] = 1.9                                     # below the minimum: stopped and finalised
    node.counters()
    assert node.writer is None and "recording stopped and finalised" in node.error
    assert mcap_io.summary_ok(node.path)
    assert not node.start("again") and "below recorder.min_free_gb = 2 GB" in node.error


@pytest.fixture
def tmpfs(tmp_path):
    d = tmp_path / "disk"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        if os.environ.get("CI") or os.geteuid() == 0:
            pytest.fail(f"cannot mount an 8 MB tmpfs: {r.stderr.strip()}")
        pytest.skip("mounting a tmpfs needs root (CI runs this as root)")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


def test_on_a_small_tmpfs(tmpfs, tmp_path):
    # 1. 8 MB is less than 10 MB: refused, nothing created, and the state says why
    bus, node = _node(tmpfs, 0.010)
    assert not node.start("big") and "below recorder.min_free_gb = 0.01 GB" in node.error
    assert not list(tmpfs.glob("*.mcap")) and node.counters()["recording"] == 0.0

    # 2. a 3 MB minimum: it records, warns below 3.75 MB, then stops and finalises the file
    bus, node = _node(tmpfs, 0.003)
    assert node.start("walk")
    warned = []
    pub = bus.publisher("sensors/noise")
    for i in range(400):
        pub.put(b'{"t": %d, "x": "%s"}' % (i, os.urandom(32 * 1024).hex().encode()))
        bus.drain()
        node.counters()
        if node.warning and node.writer is not None:
            warned.append(node.free_gb)
        if node.writer is None:
            break
    assert warned and all(0.003 <= g < 0.003 / 0.8 for g in warned)    # warned from 3 MB / 0.8 down, recording on
    assert "recording stopped and finalised" in node.error
    first = Path(node.path)
    assert mcap_io.summary_ok(first) and sessions.sidecar_path(first).exists()
    n_first = mcap_io.info(first).counts["swingsafe/sim0/sensors/noise"]
    assert n_first > 10

    # 3. no minimum: it writes until the disk is full; the cut file is recovered elsewhere
    first.unlink()
    bus, node = _node(tmpfs, 0.0)
    assert node.start("full")
    _fill(bus, node)
    assert "No space left on device" in node.error and node.lost_disk >= 1
    cut = Path(node.path)
    fixed = tmp_path / "fixed.mcap"
    assert main(["recover", str(cut), "--out", str(fixed)]) == 0
    assert mcap_io.summary_ok(fixed) and mcap_io.info(fixed).counts["swingsafe/sim0/sensors/noise"] > 10
