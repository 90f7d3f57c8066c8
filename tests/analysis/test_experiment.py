"""``swingsafe experiment`` end to end on a short configuration (real rig, planner, GP, analysis)."""
from __future__ import annotations

import json

import pytest

from services.analysis import metrics
from services.analysis.analyze_cmd import clean, load_sessions
from services.cli import main
from services.common.config import Config

SHORT = ["--set", "analysis.experiment.training_min=0.2", "--set", "analysis.experiment.trials=2",
         "--set", "analysis.experiment.trial_min=0.06", "--set", "analysis.experiment.workers=2", "--set", "gp.maxiter=15", "--set", "gp.n_inducing=8",
         # a 12 s walk cannot give the GP its 40 clean swings: no lengthening here (tests/analysis/test_protocol_user.py)
         "--set", "analysis.experiment.min_clean_swings=0"]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    import contextlib
    import io

    buf, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        rc = main(["experiment", "--out", str(out), "--seed", "3", "--json", *SHORT])
    assert rc == 0
    (out / "stderr.txt").write_text(err.getvalue())
    return out, json.loads(buf.getvalue())


def test_progress_per_stage(short_run):
    """Stage lines, the training walk's bar and the trials' bar, fed in simulated seconds by the workers."""
    err = (short_run[0] / "stderr.txt").read_text()
    for stage in ("[1/4] training walk", "[2/4] training the hip predictor", "[3/4] 2 trials", "[4/4] analysis"):
        assert stage in err, stage
    assert "trials:" in err and "done=2/2" in err
    assert "6/6 [" in err, "2 trials × 3.6 s: 3 whole simulated seconds each, counted by the workers"


def test_outputs_and_keys(short_run):
    out, doc = short_run
    for f in ("summary.json", "report.html", "training.mcap", "trial_01.mcap", "trial_02.mcap", "gp_model.json",
              "experiment.log"):
        assert (out / f).exists(), f
    assert json.loads((out / "summary.json").read_text()) == doc
    for c in ("minjerk", "reactive"):
        for k in ("swings", "trips", "trip_rate", "landing_knee_deg", "swing_grf_integral_ns",
                  "toe_vs_hip_height_slope", "counterfactual_trip_rate"):
            assert k in doc[c]
    assert {"trip_reduction", "estimation", "planner", "paper", "experiment"} <= set(doc)
    assert doc["minjerk"]["swings"] + doc["reactive"]["swings"] >= 3
    assert doc["experiment"]["recordings"] == ["training.mcap", "trial_01.mcap", "trial_02.mcap"]
    p = doc["paper"]
    assert (p["minjerk_trips"], p["reactive_trips"], p["trip_reduction"]) == (109, 35, 0.68)
    assert p["counterfactual_trip_rate"] == {"minjerk": 0.22, "reactive": 0.05}
    rows = {r["quantity"]: r for r in p["comparison"]}
    assert rows["trips, proposed"]["swingsafe"] == doc["reactive"]["trips"]
    html = (out / "report.html").read_text()
    assert "Against the paper" in html and "data:image/png;base64," in html


def test_summary_is_the_analysis_of_the_trials(short_run):
    """Sessions and the no-LIDAR re-estimation come from the trial workers; analysing the files here
    gives the same document."""
    out, doc = short_run
    again = clean(metrics.analyze(load_sessions([out / "trial_01.mcap", out / "trial_02.mcap"]), Config()))
    for k in ("minjerk", "reactive", "trip_reduction", "planner", "estimation"):
        assert again[k] == doc[k], k
    assert doc["estimation"]["heel_toe_rmse_mm_no_lidar"] > 0


def test_goals_hold_with_quantised_sensors(short_run):
    """Issue 25: the sensors read at their parts' resolution (16-bit IMU word, 14-bit encoders, 1 mm
    LIDAR, 16-bit load ADC) and estimates and plans are recorded at theirs; the seeded experiment
    still meets its goals.  The EKF's: heel/toe error in swing with the LIDAR below the paper's
    18.6 mm and below the same trials estimated without it.  Efficacy: the reactive planner trips
    no more often than minimum jerk on the same elicited swings.  (A 3.6 s trial has few swings;
    the full figures are `swingsafe experiment`'s, bench/bench_sessions.py.)"""
    _, doc = short_run
    est = doc["estimation"]
    assert est["heel_toe_rmse_mm"] is not None and est["heel_toe_rmse_mm"] < 18.6
    assert est["heel_toe_rmse_mm"] < est["heel_toe_rmse_mm_no_lidar"]
    mj, re = doc["minjerk"], doc["reactive"]
    assert mj["swings"] >= 1 and re["swings"] >= 1
    assert re["trips"] / re["swings"] <= mj["trips"] / mj["swings"]


def test_stage_times_in_the_summary(short_run):
    _, doc = short_run
    e = doc["experiment"]
    stages = ["training_s", "train_gp_s", "trials_s", "analysis_s", "total_s"]
    assert list(e["timing_s"]) == stages and list(e["cpu_s"]) == stages
    assert all(e["timing_s"][k] > 0 and e["cpu_s"][k] > 0 for k in stages)
    assert e["timing_s"]["total_s"] >= e["timing_s"]["trials_s"] and e["workers"] == 2
    assert [t["recording"] for t in e["trial_timing_s"]] == ["trial_01.mcap", "trial_02.mcap"]
    assert all(t["simulate_cpu_s"] > 0 and "estimate_cpu_s" in t for t in e["trial_timing_s"])   # both re-estimated


def test_deterministic_for_a_seed(short_run, tmp_path):
    """Trial 1 (seed 3·1000 + 1, same GP), simulated again here in this process, gives the same metrics
    as in the experiment, where it ran in a worker process beside trial 2."""
    from services.acquisition.simulate_cmd import simulate

    out, doc = short_run
    cfg = Config.load(None, [s for s in SHORT if s != "--set"])
    cfg.update({"rig.controller": "ab", "trip.enabled": True, "rig.seed": 3001, "gp.model_path": str(out / "gp_model.json")})
    simulate(cfg, 0.06, tmp_path / "again.mcap", progress=False)
    again = clean(metrics.analyze(load_sessions([tmp_path / "again.mcap"]), cfg, estimation=False))
    first = clean(metrics.analyze(load_sessions([out / "trial_01.mcap"]), cfg, estimation=False))
    for k in ("minjerk", "reactive", "trip_reduction"):
        assert again[k] == first[k]
    assert again["minjerk"]["swings"] + again["reactive"]["swings"] >= 1


def test_bad_user_gait_is_refused(tmp_path, capsys):
    bad = tmp_path / "gait.csv"
    bad.write_text("time_s,thigh_angle_deg,hip_height_m\n0.0,10,0.9\n0.0,11,0.9\n")
    assert main(["experiment", "--out", str(tmp_path / "x"), "--user-gait", str(bad), *SHORT]) == 2
    err = capsys.readouterr().err
    assert "gait.csv" in err and len(err.strip().splitlines()) == 1
    assert main(["experiment", "--out", str(tmp_path / "x"), "--user-gait", str(tmp_path / "none.csv")]) == 2
