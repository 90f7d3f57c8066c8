"""Issue 22, item 4: the trip ladder replays the planner with each layer replaced by the truth in turn."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.analysis import ladder
from services.analysis.metrics import find_swings
from services.analysis.session import Session
from services.common.config import Config
from services.common.leg_model import LegModel, LegParams

SAMPLE = Path(__file__).resolve().parents[2] / "recordings" / "samples" / "ab_trips_20s.mcap"


@pytest.fixture(scope="module")
def sample():
    return Session.load(SAMPLE)


def test_ladder_over_the_sample_trial(sample):
    cfg = Config({})
    doc = ladder.ladder([sample], cfg, None, max_swings=3)
    rows = doc["rows"]
    assert doc["swings"] == len(rows) == 3
    for r in rows:
        assert isinstance(r["avoidable"], bool) and r["ekf_gp"] in (True, False) and r["oracle"] in (True, False)
        assert r["recorded_plan"] in (True, False)
    rates = doc["rungs"]
    for k in ("minjerk_reference", "ekf_gp", "oracle", "best_possible"):
        assert 0.0 <= rates[k] <= 1.0
    assert 0.0 <= doc["avoidable_trip_rate"] <= 1.0
    assert doc["avoidable_trip_rate"] + doc["unavoidable_trip_rate"] <= rates["minjerk_reference"] + 1e-9
    assert ladder.figure(doc).png[:4] == b"\x89PNG"


def _shifted(s: Session, w, dz: float) -> Session:
    """The session with the true hip of swing ``w`` moved by ``dz`` (m)."""
    import copy

    t = copy.copy(s)
    data = s.truth.data.copy()
    sel = (data[:, s.truth.idx["t"]] >= w.t0) & (data[:, s.truth.idx["t"]] <= w.t1)
    data[sel, s.truth.idx["hip_h"]] += dz
    t.truth = type(s.truth)(list(s.truth.idx), data)
    return t


def test_a_hip_too_low_for_any_trajectory_is_unavoidable_and_a_high_one_is_not(sample):
    cfg = Config({})
    model = LegModel(LegParams())
    w = find_swings(sample)[2]
    low = _shifted(sample, w, -0.4)                    # the hip 40 cm lower: no knee/ankle can clear the ground
    assert ladder.avoidable(low, w, cfg, model) is False
    high = _shifted(sample, w, +0.3)
    assert ladder.avoidable(high, w, cfg, model) is True
    assert ladder.replay_swing(high, w, cfg, "oracle", model=model) is False
    assert ladder.replay_swing(low, w, cfg, "oracle", model=model) is True


def test_summary_names_the_largest_loss():
    rows = [{"controller": "reactive", "trip": i < 1, "minjerk_cf": True, "ekf_gp": i < 6, "truth_pose_gp": i < 5,
             "oracle": i < 1, "avoidable": True} for i in range(10)]
    doc = ladder.summarize(rows)
    assert doc["largest_loss"]["between"] == "truth_pose_gp → oracle"
    assert doc["largest_loss"]["trip_rate"] == pytest.approx(0.4)
    assert doc["avoidable_trip_rate"] == 1.0 and doc["reactive_avoided_of_avoidable"] == pytest.approx(0.9)
    # over the reactive swings: what ran, then the plans that ran followed perfectly (the drive's share)
    for r in rows:
        r["trip"], r["recorded_plan"] = True, False
    doc = ladder.summarize(rows)
    assert doc["reactive_largest_loss"]["between"] == "ran → recorded_plan"
    assert doc["reactive_largest_loss"]["trip_rate"] == pytest.approx(1.0)
