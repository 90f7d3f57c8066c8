"""Usage errors: one line on stderr naming the problem, exit code 2, no usage block (issue 15)."""
import subprocess
import sys

import pytest


@pytest.mark.parametrize("argv, fragment", [
    (["analyze"], "required: REC.mcap"),
    (["nope"], "invalid choice: 'nope'"),
    (["simulate", "--minutes", "x", "--out", "a.mcap"], "--minutes: invalid float value: 'x'"),
    (["simulate", "--minutes", "1", "--out", "a.mcap", "--controller", "best"], "--controller"),
    (["config", "--bogus"], "unrecognized arguments: --bogus"),
])
def test_argparse_error_is_one_line_exit_2(argv, fragment):
    r = subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1, r.stderr
    assert fragment in r.stderr and r.stderr.startswith("swingsafe")
    assert "usage:" not in r.stderr and "Traceback" not in r.stderr


def test_help_still_prints_usage_and_exits_0():
    r = subprocess.run([sys.executable, "-m", "services.cli", "analyze", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "usage:" in r.stdout
