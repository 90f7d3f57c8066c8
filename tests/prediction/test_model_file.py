"""Model files: exact round trip, provenance, and refusal of corrupt, foreign and wrong-version files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from services.common.errors import UserError
from services.prediction import model_file
from services.prediction.hip_predictor import HipPredictor
from services.prediction.synth import synthetic_swings


@pytest.fixture(scope="module")
def pred() -> HipPredictor:
    return HipPredictor.fit(synthetic_swings(8, 5, rate_hz=200), n_inducing=8, maxiter=60)


def _forecast(p):
    tc = 0.1 + 0.01 * np.arange(10)
    m, _ = p.joint(tc)
    return p.forecast(tc, m[0] + 0.02, m[1] - 0.01, np.linspace(0.2, 0.45, 12))


def test_round_trip_is_exact(pred, tmp_path):
    path = model_file.save(tmp_path / "m.json", pred, recordings=["a.mcap", "b.mcap"],
                           created="2026-12-15T04:00:00+00:00")
    back = model_file.load(path)
    f0, f1 = _forecast(pred), _forecast(back)
    for a in ("thigh_mean", "thigh_std", "height_mean", "height_std"):
        np.testing.assert_array_equal(getattr(f0, a), getattr(f1, a))
    prov = back.info["provenance"]
    assert prov["recordings"] == ["a.mcap", "b.mcap"]
    assert prov["swings"] == 8 and prov["samples"] == pred.info["samples"]
    assert prov["created"] == "2026-12-15T04:00:00+00:00"
    doc = json.loads(path.read_text())
    assert doc["format"] == "swingsafe.hip-gp" and doc["version"] == 1
    assert "rad" in doc["body"]["units"]["thigh_angle"] and "m" in doc["body"]["units"]["hip_height"]
    assert len(doc["body"]["outputs"]["thigh_angle"]["inducing_s"]) == 8
    assert not list(tmp_path.glob("*.tmp"))


def _write(tmp_path, doc, name="x.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return p


def _resign(doc):
    doc["checksum"] = model_file._checksum(doc["body"])
    return doc


@pytest.mark.parametrize("mutate, message", [
    (lambda d: "not json at all {", "not JSON"),
    (lambda d: {"hello": 1}, "no 'format' field"),
    (lambda d: [1, 2, 3], "no 'format' field"),
    (lambda d: {**d, "format": "gpy.model"}, "format 'gpy.model'"),
    (lambda d: {**d, "version": 2}, "version 2 is not supported"),
    (lambda d: {k: v for k, v in d.items() if k != "body"}, "no 'body'"),
])
def test_foreign_and_wrong_version_refused(pred, tmp_path, mutate, message):
    doc = model_file.to_dict(pred)
    with pytest.raises(UserError, match=message) as e:
        model_file.load(_write(tmp_path, mutate(doc)))
    assert "x.json" in str(e.value) and "\n" not in str(e.value)


def test_truncated_and_edited_files_refused(pred, tmp_path):
    path = model_file.save(tmp_path / "m.json", pred)
    text = path.read_text()
    with pytest.raises(UserError, match="not JSON"):
        model_file.load(_write(tmp_path, text[: len(text) // 2]))
    doc = json.loads(text)
    doc["body"]["outputs"]["hip_height"]["gamma"][0] += 1e-3
    with pytest.raises(UserError, match="checksum mismatch"):
        model_file.load(_write(tmp_path, doc))


@pytest.mark.parametrize("mutate, message", [
    (lambda o: o.__setitem__("Luu", np.array(o["Luu"])[:-1].tolist()), r"Luu: expected shape"),
    (lambda o: o.__setitem__("variance", o["variance"] * 1.5), "Luu: does not match"),
    (lambda o: o.__setitem__("lengthscale", -1.0), "lengthscale: expected > 0"),
    (lambda o: o["L"][0].__setitem__(1, 0.5), "L: not a lower-triangular"),
    (lambda o: o.__setitem__("kernel", "matern"), "kernel: expected 'se'"),
    (lambda o: o["rq"].pop("alpha"), r"rq.alpha: expected a finite number"),
    (lambda o: o.__setitem__("gamma", o["gamma"][:3]), r"gamma: expected shape"),
])
def test_inconsistent_contents_refused_even_with_a_valid_checksum(pred, tmp_path, mutate, message):
    doc = model_file.to_dict(pred)
    mutate(doc["body"]["outputs"]["thigh_angle"])
    with pytest.raises(UserError, match=message) as e:
        model_file.load(_write(tmp_path, _resign(doc)))
    assert "outputs.thigh_angle" in str(e.value)


def test_nan_is_refused(pred, tmp_path):
    doc = model_file.to_dict(pred)
    text = json.dumps(doc).replace(str(doc["body"]["outputs"]["hip_height"]["offset"]), "NaN", 1)
    with pytest.raises(UserError, match="not plain JSON|checksum"):
        model_file.load(_write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(UserError, match="no such GP model file"):
        model_file.load(tmp_path / "nope.json")
