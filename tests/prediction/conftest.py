"""Shared fixtures of the prediction tests."""
from __future__ import annotations

import pytest

from services.prediction import model_file
from services.prediction.hip_predictor import HipPredictor
from services.prediction.synth import synthetic_swings


@pytest.fixture(scope="session")
def gp_model_path(tmp_path_factory) -> str:
    """A small model file trained on synthetic swings (normal and trip-elicitation)."""
    pred = HipPredictor.fit(synthetic_swings(8, 21, rate_hz=200) + synthetic_swings(8, 22, rate_hz=200, trip=True),
                            n_inducing=10, maxiter=80)
    return str(model_file.save(tmp_path_factory.mktemp("gp") / "model.json", pred))


@pytest.fixture(scope="session")
def model() -> HipPredictor:
    """A predictor fitted on 20 synthetic swings (half with trip elicitation)."""
    swings = synthetic_swings(10, 1, rate_hz=250) + synthetic_swings(10, 2, trip=True, rate_hz=250)
    return HipPredictor.fit(swings, n_inducing=15)
