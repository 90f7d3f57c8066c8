"""Issue 25: every quantity recorded at its resolution (schemas/resolution.py), on its grid, in short JSON."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import msgspec
import numpy as np
import pytest

from schemas import messages as m
from schemas import resolution as R
from schemas.export import schema_text
from services.common import mcap_io

ROOT = Path(__file__).resolve().parents[2]
ENC = msgspec.json.Encoder()


def _decimals_written(x: float) -> int:
    s = ENC.encode(x).decode()
    if "e" in s or "E" in s:
        mant, exp = re.split("[eE]", s)
        return max(0, len(mant.split(".")[1]) if "." in mant else 0) - int(exp)
    return len(s.split(".")[1]) if "." in s else 0


def test_decimal_rounding_prints_short():
    """msgspec writes the shortest text of a double: rounding in decimal must give that many digits."""
    rng = np.random.default_rng(1)
    for d in (1, 2, 3, 4, 5, 6):
        for x in rng.uniform(-400, 400, 2000).tolist() + [0.1 + 0.2, 1.0000000000000002, -0.00049]:
            assert _decimals_written(R.rnd(x, d)) <= d, (x, d, ENC.encode(R.rnd(x, d)))
            assert abs(R.rnd(x, d) - x) <= 0.5 * 10.0 ** -d * (1 + 1e-9)
    assert ENC.encode(R.rnd(0.1 + 0.2, 4)) == b"0.3"
    assert math.isnan(R.rnd(math.nan, 3)) and R.rnd(math.inf, 3) == math.inf


def test_binary_steps_keep_their_counts():
    """A sensor's LSB written in decimal: the count is recoverable and the error within a quarter step."""
    for name, r in R.TABLE.items():
        if r.sig:
            continue
        if r.binary:
            assert 10.0 ** -r.decimals <= r.step / 2, name
            k = np.arange(-40000, 40000, 7)
            x = np.array([R.on_step(float(v) * r.step, r.step, r.decimals) for v in k])
            assert np.array_equal(np.round(x / r.step), k), name
            assert np.max(np.abs(x - k * r.step)) <= r.step / 4, name
        else:
            assert math.isclose(r.step, 10.0 ** -r.decimals), name


def test_significant_digits_vectorised_is_the_reference():
    rng = np.random.default_rng(2)
    a = np.concatenate([rng.lognormal(-12, 4, 5000), [1e-300, 0.99999, 0.5]])
    assert R.rnd_sig_array(a, 2) == [R.rnd_sig(x, 2) for x in a.tolist()]
    odd = np.array([0.0, -3e-5, math.inf, 12345.6])        # outside (0, 1): value by value
    out = R.rnd_sig_array(odd, 2)
    assert out[:2] == [0.0, -3e-5] and out[2] == math.inf and out[3] == 12000.0


def test_quantise_msg_is_idempotent_and_on_grid():
    rng = np.random.default_rng(3)
    v = lambda n: rng.normal(0, 1, n).tolist()   # noqa: E731
    msgs = [
        m.TruthLeg(t=1.0004999, phase="swing", swing=1, controller="reactive", hip=v(3), knee=v(3), ankle=v(3),
                   heel=v(3), toe=v(3), thigh_angle_deg=12.345678, hip_height_m=0.9123456, knee_deg=1.23456,
                   ankle_deg=-2.3456, grf_n=v(3), q=v(4)),
        m.PlanTrajectory(t=1.0, swing=1, controller="reactive", status="ok", solve_ms=1.23456789,
                         knee=m.Spline(knots_s=[0.0, 0.1234567], coeffs=[v(6)]),
                         ankle=m.Spline(knots_s=[0.0, 0.1234567], coeffs=[v(6)])),
        m.PlanBounds(t=1.0, sample_s=v(4), knee=m.JointBounds(
            toe_lower=[None, 1.23456], toe_upper=[2.3456789, None], heel_lower=v(2), heel_upper=v(2),
            region_lower=[[None, 1.00049]], region_upper=[[2.000051, None]], path=[0], lower=v(2), upper=v(2)),
            ankle=m.JointBounds(toe_lower=[], toe_upper=[], heel_lower=[], heel_upper=[], region_lower=[],
                                region_upper=[], path=[], lower=[], upper=[])),
        m.PredictHip(t=1.0, swing_time=0.0123456, horizon_s=v(5), thigh_angle_deg=v(5), thigh_angle_std=v(5),
                     hip_height_m=v(5), hip_height_std=v(5)),
    ]
    for msg in msgs:
        assert R.off_grid(msg), type(msg).__name__           # full precision is off the grid
        q = R.quantise_msg(msg)
        assert R.off_grid(q) == [], R.off_grid(q)
        again = msgspec.json.decode(ENC.encode(q), type=type(q))
        assert again == R.quantise_msg(again)                  # idempotent, and survives JSON
    assert msgs[2].knee.toe_lower == [None, 1.235] and msgs[2].knee.region_upper == [[2.0, None]]
    assert msgs[1].knee.knots_s == [0.0, 0.123457]


def test_fast_estimate_message_is_the_reference():
    """The estimator's vectorised to_message gives the same message as the plain one (rounded by the table)."""
    from services.estimation.ekf import Estimate
    from services.estimation.runner import to_message, to_message_plain

    rng = np.random.default_rng(4)
    for _ in range(300):
        x = rng.normal(0, 1, 10)
        pts = {k: tuple(rng.normal(0, 1, 3).tolist()) for k in ("hip", "knee", "ankle", "heel", "toe")}
        e = Estimate(t=1.0, q=x[0:4], p=x[4:7], v=x[7:10], points=pts, thigh_angle=float(rng.normal()),
                     hip_height=pts["hip"][2], cov_diag=rng.lognormal(-12, 3, 10), stance=bool(rng.random() < .5),
                     toe_active=False, lidar_used=True, knee=float(rng.normal()), ankle=float(rng.normal()))
        args = (round(float(rng.uniform(0, 100)), 3), float(rng.normal(0, 300)), float(rng.normal(0, 300)))
        a, b = to_message(e, *args), to_message_plain(e, *args)
        assert a == b
        assert R.off_grid(a) == []


def test_fast_batch_estimate_messages_are_the_reference():
    """The compiled path's messages (one array rounding per batch) equal the plain ones, quantised."""
    from services.estimation import kernel_layout as K
    from services.estimation.runner import _leg_message, _leg_messages

    rng = np.random.default_rng(5)
    out = rng.normal(0, 1, (10, K.NO))
    out[:, K.O_COV:K.O_COV + K.N] = rng.lognormal(-12, 3, (10, K.N))
    out[:, [K.O_STANCE, K.O_LIDAR_USED, K.O_DIVERGED]] = rng.random((10, 3)) < 0.5
    frames = [m.SensorFrame(t=round(0.001 * (i + 1), 3), gyro=[0, 0, 0], accel=[0, 0, 9.81], range_m=0.5,
                            lidar_valid=True, knee_deg=1.0, knee_vel_dps=float(rng.normal(0, 300)), ankle_deg=0.0,
                            ankle_vel_dps=float(rng.normal(0, 300)), force_n=[0, 0, 0]) for i in range(10)]
    fast = _leg_messages(out, frames)
    plain = [R.quantise_msg(_leg_message(o, f)) for o, f in zip(out.tolist(), frames)]
    assert fast == plain and all(R.off_grid(x) == [] for x in fast)


def test_schemas_state_each_fields_resolution():
    fields = m.resolution_fields()
    assert len(fields) > 60
    for tp, f, q in fields:
        desc = msgspec.json.schema(tp)["$defs"][tp.__name__]["properties"][f].get("description", "")
        assert R.TABLE[q].text() in desc, (tp.__name__, f)
    # and the exported schemas, which recordings carry, say it too
    s = json.loads(schema_text(m.Imu))
    assert "16-bit word over ±2000 °/s" in s["properties"]["gyro"]["description"]


def test_readme_table_is_the_code_table():
    text = (ROOT / "recordings" / "README.md").read_text()
    assert R.markdown() in text, "recordings/README.md: paste `python -m schemas.resolution`"


def test_sensor_defaults_are_the_tables():
    """The sensor models' steps with default knobs are the table's (one table)."""
    from services.acquisition.sensors import SensorParams, SensorSuite
    from services.common.leg_model import LegModel

    s = SensorSuite(LegModel(), SensorParams())
    assert s.gyro_lsb == R.res("gyro").step and s.d_gyro == R.res("gyro").decimals
    assert s.accel_lsb == R.res("accel").step and s.d_accel == R.res("accel").decimals
    assert s.load_lsb == R.res("load").step and s.d_load == R.res("load").decimals
    assert s.q_knee_deg == R.res("encoder_angle").step == s.q_ankle_deg
    assert s.lidar_step == R.res("lidar_range").step


@pytest.fixture(scope="module")
def short_session(tmp_path_factory):
    from services.acquisition.simulate_cmd import simulate
    from services.common.config import Config

    cfg = Config()
    cfg.update({"rig.controller": "ab", "trip.enabled": True, "rig.seed": 5})
    out = tmp_path_factory.mktemp("res") / "s.mcap"
    simulate(cfg, 4.0 / 60.0, out, progress=False)
    return out


def test_recorded_values_lie_on_their_grid(short_session):
    """Every field of every recorded message (batches' samples included) is on its grid, and the
    recording says which grid (its ``resolution`` metadata)."""
    seen: dict[str, int] = {}
    for _rig, name, msg, _lt in mcap_io.read_messages(short_session, samples=False):
        if not isinstance(msg, m.Msg):
            continue
        bad = R.off_grid(msg)
        assert bad == [], (name, bad[:3])
        seen[name] = seen.get(name, 0) + 1
    for name in ("sensors/batch", "truth/batch", "estimate/batch", "plan/trajectory", "gait/events"):
        assert seen.get(name, 0) > 0, name
    assert mcap_io.read_metadata(short_session)["resolution"] == R.metadata()
