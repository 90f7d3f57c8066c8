"""The estimation metrics' bridge to services.estimation.offline, with a stand-in offline module."""
from __future__ import annotations

import types

import pytest

from services.analysis import estimation_adapter, metrics
from services.analysis.session import Session
from services.common import mcap_io
from services.common.config import Config
from tests.analysis.synth import SwingSpec, build
from tests.analysis.test_analyze_cmd import _extra_topics


def _fake_offline(calls):
    def reestimate(messages, cfg):
        msgs = list(messages)
        calls.append(("reestimate", cfg["ekf.use_lidar"], {tp for _, tp, _, _ in msgs}))
        return ["no-lidar"] if not cfg["ekf.use_lidar"] else ["with-lidar"]

    def heel_toe_rmse_mm(est, truth, events):
        calls.append(("rmse", len(truth), len(events)))
        return 40.0 if est == ["no-lidar"] else 20.0 if est == ["with-lidar"] else 10.0

    return types.SimpleNamespace(reestimate=reestimate, heel_toe_rmse_mm=heel_toe_rmse_mm)


def test_recorded_estimate_scored_and_no_lidar_reestimated(tmp_path, monkeypatch):
    p = tmp_path / "s.mcap"
    msgs = _extra_topics(build([SwingSpec("minjerk"), SwingSpec("reactive")]))
    with mcap_io.McapWriter(p) as w:
        for rig, topic, msg, lt in msgs:
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)
    monkeypatch.setattr(estimation_adapter, "_table", lambda est: f"table:{est}")
    calls = []
    keep = {}
    out = estimation_adapter.run(_fake_offline(calls), [Session.load(p)], Config(), keep)
    assert out["heel_toe_rmse_mm"] == 10.0 and out["heel_toe_rmse_mm_no_lidar"] == 40.0   # recorded, then re-run
    assert out["lidar_improvement"] == pytest.approx(0.75)
    re = [c for c in calls if c[0] == "reestimate"]
    assert len(re) == 1 and re[0][1] is False                          # re-estimated with ekf.use_lidar = false
    assert "truth/leg" not in re[0][2] and "estimate/leg" not in re[0][2] and "sensors/load" in re[0][2]
    assert keep["no_lidar"] == {0: "table:['no-lidar']"}
    # pooled over two sessions, weighted by samples (equal here)
    out2 = estimation_adapter.run(_fake_offline([]), [Session.load(p), Session.load(p)], Config())
    assert out2["heel_toe_rmse_mm"] == pytest.approx(10.0)


def test_without_recorded_estimate_it_is_reestimated_with_lidar(tmp_path, monkeypatch):
    monkeypatch.setattr(estimation_adapter, "_table", lambda est: f"table:{est}")
    p = tmp_path / "s.mcap"
    with mcap_io.McapWriter(p) as w:
        for rig, topic, msg, lt in build([SwingSpec("minjerk")]):
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)
    calls = []
    out = estimation_adapter.run(_fake_offline(calls), [Session.load(p)], Config(), {})
    assert out["heel_toe_rmse_mm"] == 20.0 and out["heel_toe_rmse_mm_no_lidar"] == 40.0
    assert [c[1] for c in calls if c[0] == "reestimate"] == [True, False]
    assert "re-estimated" in out["note"]


def test_failures_become_a_note(tmp_path):
    s = Session.from_messages(build([SwingSpec("minjerk")]))
    s.path = str(tmp_path / "missing.mcap")
    out = metrics.estimation_stats([s], Config())
    assert out["heel_toe_rmse_mm"] is None and out["note"]


def test_recording_limit(tmp_path, monkeypatch):
    p = tmp_path / "s.mcap"
    with mcap_io.McapWriter(p) as w:
        for rig, topic, msg, lt in build([SwingSpec("minjerk")]):
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)
    monkeypatch.setattr(estimation_adapter, "_table", lambda est: None)
    cfg = Config()
    cfg.set("analysis.reestimate_max_recordings", 1)
    calls = []
    out = estimation_adapter.run(_fake_offline(calls), [Session.load(p)] * 3, cfg)
    assert len([c for c in calls if c[0] == "reestimate"]) == 2     # one recording, with and without LIDAR
    assert "first 1" in out["note"]


def test_preloaded_result_is_used_until_the_file_or_settings_change(tmp_path, monkeypatch):
    monkeypatch.setattr(estimation_adapter, "_table", lambda est: f"table:{est}")
    p = tmp_path / "s.mcap"
    with mcap_io.McapWriter(p) as w:
        for rig, topic, msg, lt in build([SwingSpec("minjerk")]):
            w.write(f"swingsafe/{rig}/{topic}", msg, lt)
    cfg = Config()
    calls = []
    ahead = estimation_adapter.session_estimation(_fake_offline(calls), str(p), cfg)
    assert (ahead.with_lidar, ahead.without_lidar) == (20.0, 40.0) and len(calls) == 4
    ahead.without_lidar = 41.0      # marks the preloaded copy
    estimation_adapter.preload(str(p), cfg, ahead)
    try:
        calls.clear()
        keep = {}
        out = estimation_adapter.run(_fake_offline(calls), [Session.load(p)], cfg, keep)
        assert out["heel_toe_rmse_mm_no_lidar"] == 41.0 and calls == [] and keep["no_lidar"] == {0: "table:['no-lidar']"}
        other = cfg.copy()
        other.set("ekf.sigma_lidar_m", 0.01)        # other EKF settings: computed again
        assert estimation_adapter.run(_fake_offline(calls), [Session.load(p)], other)["heel_toe_rmse_mm_no_lidar"] == 40.0
        calls.clear()
        with open(p, "ab") as fh:                    # the file changed: computed again
            fh.write(b"\0")
        assert estimation_adapter.run(_fake_offline(calls), [Session.load(p)], cfg)["heel_toe_rmse_mm_no_lidar"] == 40.0
        assert calls
    finally:
        estimation_adapter.clear_preloaded()
