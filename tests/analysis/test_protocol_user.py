"""Issue 22: the protocol's training walk has enough clean swings for the GP, or says why (stand-in simulate)."""
from __future__ import annotations

from pathlib import Path

from services.analysis import protocol
from services.common.config import Config


def _walker(swings_per_min: float, trip_share: float):
    calls = []

    def simulate(cfg, minutes, out, progress):
        calls.append((minutes, Path(out).name, cfg["rig.seed"]))
        n = int(round(swings_per_min * minutes))
        return {"swings": n, "tripped_swings": int(round(trip_share * n))}

    return simulate, calls


def test_training_walk_is_lengthened_until_enough_clean_swings(tmp_path):
    cfg = Config({})
    cfg.update({"analysis.experiment.training_min": 1.0, "analysis.experiment.min_clean_swings": 80,
                "analysis.experiment.training_max_factor": 3.0})
    sim, calls = _walker(50, 0.0)
    said = []
    first = tmp_path / "training.mcap"
    w = protocol._lengthen_training(cfg, cfg.copy(), sim(cfg, 1.0, first, False), first, sim, False, said.append, 4)
    assert w["lengthened"] and w["clean_swings"] == 100 and w["minutes"] == 2.0 and not w["note"]
    assert [c[1] for c in calls] == ["training.mcap", "training_02.mcap"]
    assert calls[1][2] != calls[0][2]                         # the extra walk has a seed of its own
    assert any("walking 1 min more" in m for m in said)


def test_a_shortfall_is_reported_with_its_reason(tmp_path):
    cfg = Config({})
    cfg.update({"analysis.experiment.training_min": 1.0, "analysis.experiment.min_clean_swings": 80,
                "analysis.experiment.training_max_factor": 2.0})
    sim, calls = _walker(50, 0.6)                             # a baseline that trips on 60 % of swings
    said = []
    first = tmp_path / "training.mcap"
    w = protocol._lengthen_training(cfg, cfg.copy(), sim(cfg, 1.0, first, False), first, sim, False, said.append, 4)
    assert w["minutes"] == 2.0 and w["clean_swings"] == 40
    assert "only 40 clean training swings" in w["note"] and "the baseline tripped on 60 of 100" in w["note"]
    assert any(m.strip().startswith("warning:") for m in said)
