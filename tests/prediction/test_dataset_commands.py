"""Swing extraction from recordings, and the train-gp / eval-gp commands end to end."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services import cli
from services.prediction import model_file
from services.prediction.dataset import load_swings, swings_from_messages
from tests.prediction.recording import session, write


def test_swings_from_messages_truth_only():
    msgs, laid = session(4, 3, trip_every=2, unfinished_last=True)
    sw = swings_from_messages(msgs)
    assert len(sw) == len(laid) == 3                  # the unfinished last swing is dropped
    for s, (t, a, h, trip) in zip(sw, laid):
        assert s.source == "truth"
        np.testing.assert_allclose(s.t_s, t, atol=1e-9)       # swing time restarts at each toe-off
        np.testing.assert_allclose(s.thigh_rad, a, atol=1e-12)
        np.testing.assert_allclose(s.height_m, h)
        assert s.trip == trip
        assert np.all(np.abs(s.thigh_rad + 0.1) > 0) and s.t_s[0] > 0   # no stance sample leaks in
    assert [s.trip for s in sw] == [False, True, False]


def test_estimate_preferred_when_present_and_source_choice():
    msgs, _ = session(3, 4, with_estimate=True, estimate_offset_rad=0.01)
    est = swings_from_messages(msgs)
    tru = swings_from_messages(msgs, source="truth")
    assert {s.source for s in est} == {"estimate"} and {s.source for s in tru} == {"truth"}
    np.testing.assert_allclose(est[0].thigh_rad - tru[0].thigh_rad, 0.01, atol=1e-9)
    with pytest.raises(ValueError, match="pose source"):
        swings_from_messages(msgs, source="vicon")


def test_min_samples_skips_short_swings():
    msgs, laid = session(2, 5, rate_hz=100.0)
    n = min(len(t) for t, *_ in laid)
    assert len(swings_from_messages(msgs, min_samples=n)) == 2
    assert len(swings_from_messages(msgs, min_samples=n + 100)) == 0


def test_load_swings_from_mcap(tmp_path):
    msgs, laid = session(3, 6)
    p = write(tmp_path / "a.mcap", msgs)
    sw = load_swings([p])
    assert len(sw) == 3 and sw[0].recording == str(p)
    np.testing.assert_allclose(sw[1].thigh_rad, laid[1][1], atol=1e-12)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    train = write(d / "train.mcap", session(12, 10, trip_every=2)[0])
    test = write(d / "test.mcap", session(6, 77, trip_every=2)[0])
    return d, train, test


def test_train_and_eval_commands(recordings, capsys):
    d, train, test = recordings
    model = d / "model.json"
    rc = cli.main(["train-gp", str(train), "--out", str(model), "--set", "gp.n_inducing=12", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    # issue 14: the 6 tripped swings of the 12 are not trained on
    assert summary["swings"] == 6 and summary["trip_swings"] == 0 and summary["source"] == "truth"
    pred = model_file.load(model)
    assert pred.info["excluded_trip_swings"] == 6
    assert pred.n_inducing == 12 and pred.info["provenance"]["recordings"] == [str(train)]
    assert cli.main(["eval-gp", "--model", str(model), str(test), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["swings"] == 6 and rep["trip_swings"] == 3 and rep["horizons_ms"] == [50, 100, 200]
    assert set(rep["groups"]) == {"all", "trip", "normal"}
    r100 = rep["groups"]["all"]["thigh_angle_deg"]["100"]
    assert r100["n"] > 50 and all(math.isfinite(r100[k]) for k in ("conditioned", "unconditioned", "hold"))
    assert r100["conditioned"] < r100["unconditioned"] and r100["conditioned"] < r100["hold"]
    # the table form
    assert cli.main(["eval-gp", "--model", str(model), str(test)]) == 0
    out = capsys.readouterr().out
    assert "hip_height_mm" in out and "conditioned" in out and "[trip]" in out


def test_command_errors_are_one_line_exit_2(recordings, tmp_path, capsys):
    d, train, test = recordings
    cases = [
        ["train-gp", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "m.json")],
        ["train-gp", str(train), "--out", str(tmp_path / "no" / "dir" / "m.json")],
        ["eval-gp", "--model", str(tmp_path / "nope.json"), str(test)],
        ["eval-gp", "--model", str(train), str(test)],                       # an MCAP is not a model
        ["eval-gp", "--model", str(d / "model.json"), str(test), "--horizons-ms", "50,abc"],
        ["train-gp", str(train), "--out", str(tmp_path / "m.json"), "--set", "gp.n_inducing=1"],
    ]
    (tmp_path / "empty.mcap").write_bytes(b"")
    cases.append(["train-gp", str(write(tmp_path / "stance.mcap", session(1, 1)[0][:50])),
                  "--out", str(tmp_path / "m.json")])
    for argv in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"swingsafe {argv[0]}:") and "\n" not in err and "Traceback" not in err, err
