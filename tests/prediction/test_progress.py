"""train-gp and eval-gp draw tqdm bars on a terminal and print nothing extra when piped (issue 15)."""
from __future__ import annotations

import subprocess
import sys

import pytest

from tests.analysis.test_analyze_bad_files import _run_on_pty
from tests.prediction.recording import session, write


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    return d, write(d / "train.mcap", session(8, 10)[0]), write(d / "test.mcap", session(4, 77)[0])


def _cli(*args):
    return [sys.executable, "-m", "services.cli", *map(str, args)]


def test_train_and_eval_bars_on_a_terminal(recs):
    d, train, test = recs
    rc, out, err = _run_on_pty(_cli("train-gp", train, "--out", d / "m.json", "--set", "gp.n_inducing=8"))
    assert rc == 0 and b"trained on 8 swings" in out
    assert b"\r" in err and b"reading swings" in err and b"fitting the GP on 8 swings" in err, err[:400]
    rc, out, err = _run_on_pty(_cli("eval-gp", "--model", d / "m.json", test))
    assert rc == 0 and b"RMSE" in out
    assert b"\r" in err and b"forecasting 4 swings" in err, err[:400]


def test_quiet_when_piped(recs):
    d, train, test = recs
    r = subprocess.run(_cli("train-gp", train, "--out", d / "m2.json", "--set", "gp.n_inducing=8"),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    r = subprocess.run(_cli("eval-gp", "--model", d / "m2.json", test), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stderr == "", r.stderr
