"""The RQ correlation fit: analytic gradient, and recovery of known parameters."""
from __future__ import annotations

import numpy as np
import pytest

from services.prediction.rq import RQParams, fit_rq, group_residuals, nll_and_grad, rq_kernel

DT = 0.01


def _draws(p: RQParams, seed: int, lat_scale: float = 1e-4):
    """Residual vectors of varying length and start index, drawn from N(0, lat + K_rq + σ_w² I)."""
    rng = np.random.default_rng(seed)
    lat = lambda t: lat_scale * np.exp(-0.5 * np.subtract.outer(t, t) ** 2 / 0.2 ** 2)
    out = []
    for _ in range(150):
        k0 = int(rng.integers(0, 2))
        n = int(rng.integers(30, 50))
        t = (k0 + np.arange(n)) * DT
        C = lat(t) + rq_kernel(t, t, p) + p.white_variance * np.eye(n)
        out.append((k0, rng.multivariate_normal(np.zeros(n), C, method="cholesky")))
    return out, lat


def test_gradient_matches_finite_differences():
    truth = RQParams(0.02, 0.12, 1.5, 1e-4)
    res, lat = _draws(truth, 0)
    rs = group_residuals(res[:30], lat, DT)
    p = np.log([0.015, 0.1, 2.0, 2e-4])
    _, g = nll_and_grad(p, rs)
    e = 1e-6
    num = [(nll_and_grad(p + e * np.eye(4)[i], rs)[0] - nll_and_grad(p - e * np.eye(4)[i], rs)[0]) / (2 * e)
           for i in range(4)]
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-4)


def test_fit_recovers_known_parameters():
    truth = RQParams(0.02, 0.12, 1.5, 1e-4)
    res, lat = _draws(truth, 1)
    rs = group_residuals(res, lat, DT)
    assert len(rs.families) == 2 and rs.n_vectors == 150
    fit, _ = fit_rq(rs)
    assert fit.variance == pytest.approx(truth.variance, rel=0.3)
    assert fit.lengthscale == pytest.approx(truth.lengthscale, rel=0.3)
    assert fit.white_variance == pytest.approx(truth.white_variance, rel=0.2)


def test_no_usable_residuals_is_an_error():
    with pytest.raises(ValueError, match="at least 2 samples"):
        group_residuals([(0, np.array([0.1]))], lambda t: np.zeros((t.size, t.size)), DT)
