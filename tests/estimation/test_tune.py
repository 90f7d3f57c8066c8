"""``swingsafe tune-ekf``: fits a LIDAR mounting error out of a recording and writes a loadable config."""
from __future__ import annotations

import argparse
import re

import numpy as np
import pytest

from services.common.config import Config, read_toml
from services.common.errors import UserError
from services.common.leg_model import LegModel, LegParams
from services.common.mcap_io import McapWriter
from services.estimation import tune_cmd
from services.estimation.synthetic import make_walk
from tests.estimation.test_node_offline import sensor_messages, truth_messages

TOPIC = {"Imu": "sensors/imu", "Lidar": "sensors/lidar", "Joints": "sensors/joints", "Load": "sensors/load",
         "TruthLeg": "truth/leg", "GaitEvent": "gait/events"}


def _record(path, w):
    with McapWriter(path) as wr:
        for m in sensor_messages(w) + truth_messages(w):
            wr.write(f"swingsafe/sim0/{TOPIC[type(m).__name__]}", m, int(m.t * 1e9))


@pytest.fixture(scope="module")
def mounted_wrong(tmp_path_factory):
    """The rig's LIDAR is pitched 4° more than the nominal mounting the EKF starts from."""
    truth_model = LegModel(LegParams(lidar_rpy_deg=(0.0, -19.0, 0.0)))
    w = make_walk(1, seed=31, truth_model=truth_model, t_stance=0.45, t_swing=0.35)
    path = tmp_path_factory.mktemp("tune") / "rec.mcap"
    _record(path, w)
    return path


def _args(**kw):
    p = argparse.ArgumentParser()
    tune_cmd.add_arguments(p)
    argv = [str(kw.pop("rec"))]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def test_problem_encodes_and_clips_values():
    prob = tune_cmd.Problem([], Config(), "all")
    x0 = prob.x0()
    assert len(x0) == 4 + 6
    cfg = prob.config(x0)
    for k in tune_cmd.SIGMAS + tune_cmd.MOUNT:
        assert cfg[k] == pytest.approx(Config()[k])
    x = x0.copy()
    x[prob.names.index(("ekf.sigma_gyro_rps", None))] = 50.0   # exp(50) rad/s: clipped into the key's range
    assert prob.config(x)["ekf.sigma_gyro_rps"] == Config().param("ekf.sigma_gyro_rps").hi


def test_tune_reduces_the_error_of_a_mounting_error_and_writes_a_config(mounted_wrong, tmp_path, capsys):
    out = tmp_path / "fit.toml"
    rc = tune_cmd.run(_args(rec=mounted_wrong, out=out, seconds=1.3, max_evals=6, only="mounting"), Config())
    assert rc == 0
    text = capsys.readouterr().out
    m = re.search(r"whole recordings: ([0-9.]+) -> ([0-9.]+) mm", text)
    assert m and str(out) in text
    before, after = float(m.group(1)), float(m.group(2))
    assert after < before
    fitted = Config(read_toml(out))           # a valid configuration file with the fitted keys
    assert fitted["ekf.lidar_rpy_corr_deg"][1] < -0.5      # the pitch correction moved toward the true −4°
    assert "# heel/toe RMSE in swing:" in out.read_text()


def test_tune_refuses_bad_input(tmp_path):
    with pytest.raises(UserError, match="no such recording"):
        tune_cmd.run(_args(rec=tmp_path / "missing.mcap"), Config())
    w = make_walk(1, seed=1)
    p = tmp_path / "no_truth.mcap"
    with McapWriter(p) as wr:
        for m in sensor_messages(w, stop=50):
            wr.write(f"swingsafe/sim0/{TOPIC[type(m).__name__]}", m, int(m.t * 1e9))
    with pytest.raises(UserError, match="no truth"):
        tune_cmd.run(_args(rec=p), Config())
