"""``swingsafe analyze`` end to end on a constructed recording: JSON, figures, report, bad input."""
from __future__ import annotations

import json

import numpy as np

from schemas import messages as m
from services.analysis import plots
from services.analysis.metrics import swing_records
from services.analysis.session import Session
from services.cli import main
from services.common import mcap_io
from services.common.config import Config
from tests.analysis.synth import SwingSpec, build
from tests.analysis.test_metrics import truth_specs


def _extra_topics(msgs):
    """Add estimate/leg (truth + 1 cm), a forecast and full plan/bounds so every figure can be drawn."""
    out = list(msgs)
    t0 = next(x[2].t for x in msgs if x[1] == "gait/events" and x[2].kind == "toe_off")
    for rig, topic, msg, lt in msgs:
        if topic == "truth/leg":
            e = m.EstimateLeg(t=msg.t, q=[1, 0, 0, 0], p=[0, 0, 0.5], v=[0, 0, 0],
                              hip=msg.hip, knee=msg.knee, ankle=msg.ankle, heel=msg.heel,
                              toe=[msg.toe[0], msg.toe[1], msg.toe[2] + 0.01], thigh_angle_deg=msg.thigh_angle_deg,
                              hip_height_m=msg.hip_height_m, cov_diag=[0.0] * 10)
            out.append((rig, "estimate/leg", e, lt))
    h = list(np.linspace(0.1, 0.4, 16))
    out.append(("sim0", "predict/hip", m.PredictHip(
        t=t0 + 0.1, swing_time=0.1, horizon_s=h, thigh_angle_deg=[10.0] * 16, thigh_angle_std=[1.0] * 16,
        hip_height_m=[0.9] * 16, hip_height_std=[0.01] * 16, swing=0, n_conditioning=5,
        cond_time_s=[0.0, 0.02, 0.04, 0.06, 0.08], cond_thigh_angle_deg=[9, 9.5, 10, 10, 10],
        cond_hip_height_m=[0.9] * 5), int((t0 + 0.1) * 1e9)))
    out.sort(key=lambda x: x[3])
    return out


def _write(path, msgs, metadata=None):
    with mcap_io.McapWriter(path, metadata=metadata) as w:
        for rig, topic, msg, lt in msgs:
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)


def test_analyze_json_plots_report(tmp_path, capsys):
    rec = tmp_path / "s.mcap"
    _write(rec, _extra_topics(build(truth_specs())), {"session": {"trip_elicitation": "true"}})
    rc = main(["analyze", str(rec), "--json", "--plots", str(tmp_path / "figs"), "--report", str(tmp_path / "r.html"),
               "--no-estimation"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["minjerk"]["swings"] == 3 and doc["reactive"]["trips"] == 1
    assert doc["trip_reduction"] == 0.5
    for k in ("swings", "trips", "trip_rate", "landing_knee_deg", "swing_grf_integral_ns",
              "toe_vs_hip_height_slope", "counterfactual_trip_rate"):
        assert k in doc["minjerk"] and k in doc["reactive"]
    assert set(doc["estimation"]) >= {"heel_toe_rmse_mm", "heel_toe_rmse_mm_no_lidar"}
    assert set(doc["planner"]) >= {"cycle_ms_p50", "cycle_ms_p99", "qp_failures", "fallbacks"}
    figs = sorted(p.name for p in (tmp_path / "figs").iterdir())
    # Fig. 4 has full bounds only in a planner recording; the constructed session's are degenerate but drawable
    for name in ("fig2_ekf_sticks", "fig3_forecast", "fig5_trajectories", "fig6_landing_knee_kde",
                 "fig7_grf_integral_kde", "fig8_toe_vs_hip"):
        assert f"{name}.png" in figs, doc["figures"]
    html = (tmp_path / "r.html").read_text()
    assert html.count("data:image/png;base64,") == len(figs)
    assert "minimum jerk" in html and "0.5" in html


def test_figures_skip_with_a_note_when_topics_are_missing(tmp_path):
    s = Session.from_messages(build([SwingSpec("minjerk"), SwingSpec("reactive")], truth=False))
    cfg = Config()
    drawn = {d.name: d for d in plots.draw_all(plots.Context([s], swing_records([s], cfg), cfg))}
    for name in ("fig2_ekf_sticks", "fig3_forecast", "fig4_bounds", "fig8_toe_vs_hip"):
        assert drawn[name].png is None and "needs" in drawn[name].note
    assert drawn["fig5_trajectories"].png is not None   # encoders are enough
    assert drawn["fig6_landing_knee_kde"].png is not None


def test_text_output_and_bad_files(tmp_path, capsys):
    rec = tmp_path / "s.mcap"
    _write(rec, build(truth_specs()))
    assert main(["analyze", str(rec), "--no-estimation"]) == 0
    out = capsys.readouterr().out
    assert "trip rate" in out and "minjerk" in out
    assert main(["analyze", str(tmp_path / "nope.mcap")]) == 2
    assert "nope.mcap" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_text("garbage")
    assert main(["analyze", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.mcap" in err and len(err.strip().splitlines()) == 1
