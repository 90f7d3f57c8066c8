"""The numbered examples run, and show what they say they show."""
import importlib.util
import math
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name.replace(".py", ""), EXAMPLES / name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_examples_are_numbered_and_all_tested():
    assert sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py")) == [
        "01_plan_one_swing.py", "02_estimate_a_recording.py", "03_forecast_the_hip.py"]


def test_01_the_reactive_plan_clears_a_drop_that_minimum_jerk_strikes():
    out = _load("01_plan_one_swing.py").main()
    for mode in ("alternating", "joint"):
        assert out[mode]["minjerk_clearance_m"] < 0.0
        assert out[mode]["reactive_clearance_m"] > 0.0
        assert set(out[mode]["statuses"]) <= {"ok", "soft"}


def test_02_the_ekf_tracks_heel_and_toe_better_with_the_lidar():
    out = _load("02_estimate_a_recording.py").main(seconds=6.0)
    assert math.isfinite(out["with_lidar"]) and math.isfinite(out["without_lidar"])
    assert 0.0 < out["with_lidar"] < 30.0
    assert out["with_lidar"] <= out["without_lidar"]


def test_03_the_forecast_is_within_its_own_uncertainty():
    out = _load("03_forecast_the_hip.py").main()
    fc = out["forecast"]
    assert fc.finite()
    assert out["hip_rmse_mm"] < 3.0 * 1000.0 * float(fc.height_std.mean())


if __name__ == "__main__":
    pytest.main([__file__])
