"""The user gait model and the user-gait CSV loader."""
from __future__ import annotations

import json

import numpy as np
import pytest

from services.acquisition.gait_model import DEFAULT_GAIT_PATH, GaitModel, GaitParams
from services.acquisition.user_gait_csv import CsvGait, load_user_gait_csv
from services.common.errors import UserError


def test_default_coefficients_carry_provenance_and_no_data():
    c = json.loads(DEFAULT_GAIT_PATH.read_text())
    assert set(c["provenance"]) >= {"thigh", "hip_height", "script"}
    assert "sha256" in c["provenance"]["thigh"]
    # Derived numbers only: a handful of coefficients, not samples.
    assert len(c["thigh_angle_deg"]) == len(c["hip_height_m"]) < 40
    assert 0.5 < c["stance_fraction"] < 0.7


def test_same_seed_same_strides_and_different_seed_differs():
    a = [GaitModel(rng=np.random.default_rng(4)).next_stride() for _ in range(1)]
    g1, g2, g3 = (GaitModel(rng=np.random.default_rng(s)) for s in (4, 4, 5))
    s1 = [g1.next_stride() for _ in range(5)]
    s2 = [g2.next_stride() for _ in range(5)]
    s3 = [g3.next_stride() for _ in range(5)]
    assert all(np.array_equal(x.thigh, y.thigh) and x.n_stance == y.n_stance for x, y in zip(s1, s2))
    assert any(x.n != y.n or not np.allclose(x.thigh[:100], y.thigh[:100]) for x, y in zip(s1, s3))
    assert a[0].n == s1[0].n


def test_stride_variability_matches_calibration():
    g = GaitModel(GaitParams(variability=1.0), rng=np.random.default_rng(0))
    strides = [g.next_stride() for _ in range(250)]
    d = np.array([s.duration_s for s in strides])
    cv = d.std() / d.mean()
    want = g.c["variability"]["stride_s_cv"]
    assert cv == pytest.approx(want, rel=0.2)
    assert d.mean() == pytest.approx(g.stride_s, rel=0.01)
    # Without variability every stride is the same.
    g0 = GaitModel(GaitParams(variability=0.0), rng=np.random.default_rng(0))
    assert len({g0.next_stride().n for _ in range(5)}) == 1


def test_strides_join_continuously():
    g = GaitModel(rng=np.random.default_rng(2))
    prev = g.next_stride()
    for _ in range(10):
        s = g.next_stride()
        step = abs(s.thigh[0] - prev.thigh[-1])
        typical = np.max(np.abs(np.diff(prev.thigh)))
        assert step <= 3 * typical
        prev = s


def test_speed_scales_cadence_and_amplitude():
    slow = GaitModel(GaitParams(speed_m_s=0.9, variability=0.0)).next_stride()
    fast = GaitModel(GaitParams(speed_m_s=1.6, variability=0.0)).next_stride()
    assert fast.duration_s < slow.duration_s
    assert np.ptp(fast.thigh) > np.ptp(slow.thigh)


def _write_csv(path, rows, header="time_s,thigh_angle_deg,hip_height_m,stance"):
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")


def _good_rows(n_strides=3, hz=100):
    g = GaitModel(GaitParams(variability=0.0))
    rows, t = [], 0.0
    for _ in range(n_strides):
        s = g.next_stride()
        for i in range(0, s.n, 1000 // hz):
            rows.append([round(t + i / 1000, 4), round(float(np.degrees(s.thigh[i])), 4), round(float(s.hip[i]), 5),
                         1 if i < s.n_stance else 0])
        t += s.n / 1000
    return rows


def test_good_csv_loads_and_loops(tmp_path):
    p = tmp_path / "u.csv"
    _write_csv(p, _good_rows(4))
    gait = CsvGait(p)
    assert gait.describe()["strides_in_file"] == 2      # four strides: two complete between heel-strike rises
    strides = [gait.next_stride() for _ in range(5)]
    assert all(0.9 < s.duration_s < 1.4 and 0.5 < s.stance_s / s.duration_s < 0.7 for s in strides)


def test_csv_without_stance_column_cuts_at_thigh_peaks(tmp_path):
    p = tmp_path / "u.csv"
    rows = [r[:3] for r in _good_rows(4)]
    _write_csv(p, rows, header="time_s,thigh_angle_deg,hip_height_m")
    gait = CsvGait(p)
    s = gait.next_stride()
    assert 0.9 < s.duration_s < 1.4


@pytest.mark.parametrize("mutate, row, words", [
    (lambda rows: rows.__setitem__(5, rows[5][:2]), 6, "missing column"),
    (lambda rows: rows[7].__setitem__(0, rows[6][0]), 8, "does not increase"),
    (lambda rows: rows[9].__setitem__(1, "nan"), 10, "finite"),
    (lambda rows: rows[11].__setitem__(2, 1.45), 12, "hip_height_m"),
    (lambda rows: rows[13].__setitem__(1, -85.0), 14, "thigh"),
    (lambda rows: rows[15].__setitem__(1, "abc"), 16, "not a number"),
    (lambda rows: [r.__setitem__(0, r[0] + (0.03 if i >= 20 else 0.0)) for i, r in enumerate(rows)], 21, "50 Hz"),
])
def test_bad_rows_are_refused_with_their_number(tmp_path, mutate, row, words):
    rows = _good_rows(2)
    mutate(rows)
    p = tmp_path / "bad.csv"
    _write_csv(p, rows)
    with pytest.raises(UserError) as e:
        load_user_gait_csv(p)
    msg = str(e.value)
    assert f"row {row} " in msg and str(p) in msg and words in msg


def test_missing_header_column(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("time_s,thigh_angle_deg\n0,1\n0.01,2\n")
    with pytest.raises(UserError, match="hip_height_m"):
        load_user_gait_csv(p)


def test_cli_exit_2_names_the_row(tmp_path, capsys):
    from services.cli import main

    rows = _good_rows(2)
    rows[3][2] = 0.2
    p = tmp_path / "bad.csv"
    _write_csv(p, rows)
    code = main(["simulate", "--minutes", "0.01", "--user-gait", str(p), "--out", str(tmp_path / "r.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and "row 4" in err[0] and "bad.csv" in err[0]
    assert not (tmp_path / "r.mcap").exists()
