"""``analyze`` on files that are not whole recordings: exit 2, one line saying what was found and what
``swingsafe recover`` can do; and its progress bars: on a terminal only (issue 15)."""
from __future__ import annotations

import os
import pty
import subprocess
import sys

import pytest

from tests.analysis.synth import build
from tests.analysis.test_analyze_cmd import _extra_topics, _write
from tests.analysis.test_metrics import truth_specs


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    p = tmp_path_factory.mktemp("rec") / "good.mcap"
    _write(p, _extra_topics(build(truth_specs())), {"session": {"trip_elicitation": "true"}})
    return p


def _analyze(*args, **kw):
    return subprocess.run([sys.executable, "-m", "services.cli", "analyze", "--no-estimation", *map(str, args)],
                          capture_output=True, text=True, timeout=120, **kw)


def _cases(good, d):
    data = good.read_bytes()
    files = {
        "empty": (b"", ["empty file (0 bytes)"]),
        "foreign": (b'{"not": "mcap"}\n', ["not an MCAP file", "JSON text"]),
        "magic_only": (data[:5], ["cut inside the MCAP magic"]),
        "head_1000": (data[:1000], ["recording cut short (1000 bytes", "no complete chunk"]),
        "no_footer": (data[:-40], ["recording cut short", "messages readable up to log time",
                                   "swingsafe recover"]),
    }
    out = {}
    for name, (content, frags) in files.items():
        p = d / f"{name}.mcap"
        p.write_bytes(content)
        out[name] = (p, frags)
    return out


@pytest.mark.parametrize("name", ["empty", "foreign", "magic_only", "head_1000", "no_footer"])
def test_bad_file_exits_2_with_one_line(good, tmp_path, name):
    p, frags = _cases(good, tmp_path)[name]
    r = _analyze(p)
    assert r.returncode == 2, r.stdout + r.stderr
    assert r.stdout == ""                     # no all-zero table
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert str(p) in r.stderr and "swingsafe recover" in r.stderr
    for f in frags:
        assert f in r.stderr, (f, r.stderr)


def test_good_file_still_analyses_and_is_quiet_when_piped(good):
    r = _analyze(good)
    assert r.returncode == 0, r.stderr
    assert "swings" in r.stdout
    assert r.stderr == ""                     # no bar, no carriage returns into a pipe or a log file


def _run_on_pty(argv) -> tuple[int, bytes, bytes]:
    """Run with stderr on a pseudo-terminal of 100 columns (tqdm sizes its bar to it; an unsized
    pty has 0 columns, where tqdm draws nothing); returns (exit code, stdout, what the terminal got)."""
    import fcntl
    import struct
    import termios
    import threading

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    got = []

    def drain():
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:      # EIO: the child closed the terminal
                return
            if not chunk:
                return
            got.append(chunk)

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    try:
        p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=slave)
        os.close(slave)
        slave = None
        out, _ = p.communicate(timeout=120)
        th.join(5)
    finally:
        if slave is not None:
            os.close(slave)
        os.close(master)
    return p.returncode, out, b"".join(got)


def test_progress_bar_on_a_terminal(good):
    """stderr on a terminal: tqdm draws (carriage returns and the stage names)."""
    rc, out, err = _run_on_pty([sys.executable, "-m", "services.cli", "analyze", "--no-estimation", str(good)])
    assert rc == 0
    assert b"\r" in err and b"reading" in err and b"metrics" in err, err[:500]
    assert b"swings" in out
