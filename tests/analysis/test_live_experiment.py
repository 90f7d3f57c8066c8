"""``swingsafe experiment --live``: the protocol in the live lab, end to end, shortened.

Two live labs in turn (a minimum-jerk training walk, then an ``ab`` trial with elicitation), each
recorded by the recorder service, the GP trained between them; the summary is ``analyze``'s of the
trial plus the live path's health, read from the trial recording.
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.common import mcap_io
from tests.conftest import ROOT

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("live")
    p = subprocess.run([sys.executable, "-m", "services.cli", "experiment", "--live", "--minutes", "0.4",
                        "--train-minutes", "0.4", "--seed", "4", "--out", str(out), "--json", "--no-progress"],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=420)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, json.loads(p.stdout), p.stderr


def test_both_sessions_are_recorded_by_the_recorder_and_complete(live_run):
    out, doc, _ = live_run
    for name in ("training.mcap", "trial.mcap"):
        assert mcap_io.summary_ok(out / name), name
    info = mcap_io.info(out / "trial.mcap")
    keys = {k.split("/", 2)[2] for k in info.counts}
    assert {"sensors/batch", "estimate/batch", "truth/batch", "plan/trajectory", "predict/hip",
            "gait/events"} <= keys
    # the estimator answered (nearly) every sensor batch: the recorder and the estimator start together
    n = {k.split("/", 2)[2]: c for k, c in info.counts.items()}
    assert n["estimate/batch"] >= 0.98 * n["sensors/batch"], n
    assert (out / "gp-model.npz").exists() or doc["experiment"]["gp"].get("model")


def test_the_summary_is_analyze_of_the_trial_with_both_controllers(live_run):
    _, doc, _ = live_run
    assert doc["experiment"]["live"] is True
    assert doc["minjerk"]["swings"] > 0 and doc["reactive"]["swings"] > 0
    assert "trip_reduction" in doc


def test_the_live_health_says_the_reactive_planner_steered(live_run):
    """The product claim of the live lab: reactive swings get reactive plans, not fallbacks."""
    _, doc, _ = live_run
    lv = doc["live"]
    assert lv["reactive_plans"] > 50
    assert lv["good_fraction"] >= 0.9, lv
    # the estimator keeps up: every sensor batch answered, the queue bounded (one batch = 10 ms of frames;
    # before the batches it grew without bound, by seconds)
    assert lv["estimator"]["backlog_max_batches"] <= 10, lv["estimator"]
    assert lv["estimation_hop_ms"]["n"] > 1000 and lv["estimation_hop_ms"]["p50"] < 50, lv["estimation_hop_ms"]
    assert set(lv["cpu_percent"]) >= {"router", "acquisition", "estimation", "prediction", "planning", "recorder"}
