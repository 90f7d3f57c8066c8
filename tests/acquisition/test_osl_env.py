"""The leg's environment: its own tests (tests/acquisition/osl_env) run with .venv-osl.

opensourceleg 3.5 needs numpy < 2 and the main environment has numpy 2, so the leg's tests run in
the leg's environment, built beside the main one by `make venv-osl` (and by .ci/run).  Missing, it
is a failure that says how to build it, not a skip."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

from tests.conftest import ROOT

OSL_PYTHON = Path(os.environ.get("SWINGSAFE_OSL_PYTHON", ROOT / ".venv-osl" / "bin" / "python"))


def osl_python() -> Path:
    assert OSL_PYTHON.exists(), (f"the leg's environment is missing ({OSL_PYTHON}): build it with `make venv-osl` "
                                 "(opensourceleg 3.5 and numpy < 2 beside the main .venv), or point "
                                 "SWINGSAFE_OSL_PYTHON at its python")
    return OSL_PYTHON


def test_the_legs_own_tests_pass_in_the_legs_environment():
    py = osl_python()
    v = subprocess.run([str(py), "-c", "import numpy, opensourceleg; print(numpy.__version__)"],
                       capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr[-2000:]
    assert int(v.stdout.split(".")[0]) < 2                  # the reason for the second environment
    r = subprocess.run([str(py), "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/acquisition/osl_env"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    tail = (r.stdout + r.stderr)[-4000:]
    assert r.returncode == 0, tail
    assert " passed" in r.stdout and " failed" not in r.stdout, tail
