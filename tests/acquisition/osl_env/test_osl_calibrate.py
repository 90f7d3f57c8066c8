"""`swingsafe calibrate --source osl` on the SDK's offline devices, fed a standing trial with known
encoder zeros and IMU mounting (the leg's environment)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from services.acquisition.osl.calibrate import _gravity_in_imu
from services.acquisition.osl.feed import COLUMNS
from services.cli import main
from services.common.config import read_toml


def standing_feed(path, knee_raw_deg, ankle_raw_deg, rpy, thigh_deg, n=1500, move_deg=0.0, seed=3):
    rng = np.random.default_rng(seed)
    g = 9.81 * _gravity_in_imu(rpy, thigh_deg)
    rows = np.zeros((n, len(COLUMNS)))
    t = np.arange(n) / 1000
    rows[:, 0] = np.radians(knee_raw_deg + move_deg * np.sin(2 * np.pi * t)) + rng.normal(0, 2e-4, n)
    rows[:, 1] = np.radians(ankle_raw_deg) + rng.normal(0, 2e-4, n)
    rows[:, 6:9] = g + rng.normal(0, 0.02, (n, 3))
    rows[:, 9:12] = [0.01, -0.02, 0.005]
    rows[:, 14] = 700.0
    rows[:, 15] = np.nan
    np.savez_compressed(path, rows=rows, columns=np.array(COLUMNS), t=t)


def leg_toml(tmp_path, feed, extra=""):
    p = tmp_path / "leg.toml"
    p.write_text(f"""[acquisition]\nsource = "osl"\n[osl]\noffline = true\noffline_feed = "{feed}"
knee_encoder_sign = -1.0\nstanding_knee_deg = 2.0\nstanding_thigh_deg = 4.0\n[leg]\nimu_rpy_deg = [0.0, 0.0, 12.0]
thigh_length_m = 0.41\n{extra}""")
    return p


def test_standing_trial_fits_zeros_and_imu_mounting(tmp_path, capsys):
    feed = tmp_path / "stand.npz"
    standing_feed(feed, knee_raw_deg=31.0, ankle_raw_deg=-7.5, rpy=(4.0, -9.0, 12.0), thigh_deg=4.0)
    cfg_path = leg_toml(tmp_path, feed)
    out = tmp_path / "fitted.toml"
    assert main(["calibrate", "--source", "osl", "--config", str(cfg_path), "--seconds", "1.5", "--out", str(out)]) == 0
    v = read_toml(out)
    # knee = sign (encoder − zero): with sign −1 and 2° standing, zero = 31 − (−1)(2) = 33°
    assert v["osl.knee_encoder_zero_deg"] == pytest.approx(33.0, abs=0.02)
    assert v["osl.ankle_encoder_zero_deg"] == pytest.approx(-7.5, abs=0.02)
    roll, pitch, yaw = v["leg.imu_rpy_deg"]
    # 0.02 m/s² of noise over 1500 samples: the mean direction is good to ~0.01°
    assert (roll, pitch, yaw) == (pytest.approx(4.0, abs=0.05), pytest.approx(-9.0, abs=0.05), 12.0)
    assert v["leg.thigh_length_m"] == 0.41 and v["osl.knee_encoder_sign"] == -1.0     # the rest kept
    assert "gravity 9.81" in capsys.readouterr().out


def test_a_leg_that_moved_or_a_bad_imu_is_refused(tmp_path, capsys):
    feed = tmp_path / "moving.npz"
    standing_feed(feed, 31.0, -7.5, (0.0, 0.0, 0.0), 0.0, move_deg=5.0)
    out = tmp_path / "fitted.toml"
    args = ["calibrate", "--source", "osl", "--config", str(leg_toml(tmp_path, feed)), "--seconds", "1.5", "--out", str(out)]
    assert main(args) == 2
    assert "knee moved during the standing trial" in capsys.readouterr().err and not out.exists()
    z = dict(np.load(feed))
    z["rows"][:, 0] = np.radians(31.0)
    z["rows"][:, 6:9] /= 9.81                      # an IMU reporting g, not m/s²
    np.savez_compressed(feed, **z)
    assert main(args) == 2
    assert "not g" in capsys.readouterr().err
