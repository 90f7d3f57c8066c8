"""The container entry point loads the lab secret from a file and runs the real CLI."""
from __future__ import annotations

import subprocess
import sys

import pytest

from services.lab.entry import load_file_envs


def test_secret_is_read_from_the_file(tmp_path):
    f = tmp_path / "lab-secret"
    f.write_text("abc123\n")
    env = load_file_envs({"SWINGSAFE_LAB_SECRET_FILE": str(f)})
    assert env["SWINGSAFE_LAB_SECRET"] == "abc123"
    # an explicit secret wins
    assert load_file_envs({"SWINGSAFE_LAB_SECRET_FILE": str(f), "SWINGSAFE_LAB_SECRET": "x"})["SWINGSAFE_LAB_SECRET"] == "x"


def test_a_missing_secret_file_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit) as e:
        load_file_envs({"SWINGSAFE_LAB_SECRET_FILE": str(tmp_path / "nope")})
    assert e.value.code == 2


def test_entry_runs_swingsafe():
    r = subprocess.run([sys.executable, "-m", "services.lab.entry", "config", "--defaults"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "[lab]" in r.stdout and "router_port = 7447" in r.stdout
