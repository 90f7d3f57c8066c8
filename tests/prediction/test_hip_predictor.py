"""HipPredictor: eqs. 24–26 conditioning (sign erratum), calibration, forecasts on held-out swings."""
from __future__ import annotations

import numpy as np
import pytest

from services.prediction import fitc
from services.prediction.hip_predictor import HipPredictor, OutputModel, validate_swings
from services.prediction.rq import RQParams
from services.prediction.synth import synthetic_swings


def _dense_conditional(model, tc, yc, tf):
    """Eq. 26 written out with dense matrices from the joint of eq. 24 (erratum sign)."""
    nc = len(tc)
    mean, cov = model.joint(np.concatenate([tc, tf]), measured=False)
    out_m, out_s = [], []
    for k, om in enumerate((model.thigh, model.height)):
        S = cov[k]
        Scc = S[:nc, :nc] + om.rq.white_variance * np.eye(nc)
        Sfc = S[nc:, :nc]
        m = mean[k, nc:] + Sfc @ np.linalg.solve(Scc, yc[k] - mean[k, :nc])
        v = np.diag(S[nc:, nc:] - Sfc @ np.linalg.solve(Scc, Sfc.T))
        out_m.append(m)
        out_s.append(np.sqrt(v))
    return out_m, out_s


def test_forecast_equals_dense_eq26(model):
    tc = 0.1234 + 0.01 * np.arange(10)
    tf = np.linspace(0.23, 0.5, 20)
    mean, _ = model.joint(tc)
    yc = mean + np.array([[0.05], [-0.02]]) * np.linspace(0, 1, 10)
    f = model.forecast(tc, yc[0], yc[1], tf)
    (mt, mh), (st, sh) = _dense_conditional(model, tc, yc, tf)
    # the fast path folds the stable form's triangular solves into one M×M matrix: 1e-7 agreement
    np.testing.assert_allclose(f.thigh_mean, mt, rtol=1e-7)
    np.testing.assert_allclose(f.height_mean, mh, rtol=1e-7)
    np.testing.assert_allclose(f.thigh_std, st, rtol=1e-6)
    np.testing.assert_allclose(f.height_std, sh, rtol=1e-6)
    assert f.n_conditioning == 10 and f.finite()


def test_conditioning_pulls_toward_the_samples(model):
    """The erratum: samples above the prior mean move the forecast up (the printed sign moves it down)."""
    tc = 0.05 + 0.01 * np.arange(10)
    tf = np.array([0.155, 0.2])
    mean_c, _ = model.joint(tc)
    u = model.unconditioned(tf)
    for sign in (+1.0, -1.0):
        f = model.forecast(tc, mean_c[0] + sign * 0.08, mean_c[1] + sign * 0.03, tf)
        assert np.all(sign * (f.thigh_mean - u.thigh_mean) > 0)
        assert np.all(sign * (f.height_mean - u.height_mean) > 0)
        # and the first future sample lands between the prior mean and the measured offset
        assert 0 < sign * (f.thigh_mean[0] - u.thigh_mean[0]) < 0.08 + 1e-9
    # conditioning never increases the spread
    f = model.forecast(tc, mean_c[0], mean_c[1], tf)
    assert np.all(f.thigh_std <= u.thigh_std + 1e-12) and np.all(f.height_std <= u.height_std + 1e-12)
    np.testing.assert_allclose(f.thigh_mean, u.thigh_mean, atol=1e-9)  # samples on the mean: no pull


def test_trajectories_drawn_from_the_model(model):
    """On trajectories sampled from eq. 24 itself, conditioning beats the unconditioned mean and is calibrated."""
    rng = np.random.default_rng(0)
    grid = np.arange(0, 40) * 0.01
    mean, cov = model.joint(grid, measured=True)
    draws = [rng.multivariate_normal(mean[k], cov[k], size=300, method="cholesky") for k in range(2)]
    c, h = slice(5, 15), 24          # condition on 50–140 ms, forecast 240 ms (100 ms ahead)
    err_c, err_u, z2 = [], [], []
    for i in range(300):
        f = model.forecast(grid[c], draws[0][i, c], draws[1][i, c], grid[h:h + 1])
        u = model.unconditioned(grid[h:h + 1])
        for k, (fm, fs, um, om) in enumerate(((f.thigh_mean, f.thigh_std, u.thigh_mean, model.thigh),
                                              (f.height_mean, f.height_std, u.height_mean, model.height))):
            truth = draws[k][i, h]
            err_c.append((k, fm[0] - truth))
            err_u.append((k, um[0] - truth))
            z2.append((fm[0] - truth) ** 2 / (fs[0] ** 2 + om.rq.white_variance))
    for k in range(2):
        rc = np.sqrt(np.mean([e ** 2 for j, e in err_c if j == k]))
        ru = np.sqrt(np.mean([e ** 2 for j, e in err_u if j == k]))
        assert rc < 0.8 * ru
    assert 0.8 < np.mean(z2) < 1.25


def test_held_out_trip_swings_beat_baselines(model):
    """Held-out seeds: at 100 ms, conditioning on the last 10 samples beats the unconditioned mean
    for both outputs and holding the last value for the thigh angle."""
    se = {"cond": np.zeros(2), "unc": np.zeros(2), "hold": np.zeros(2)}
    n = 0
    for t, a, hh in synthetic_swings(12, 99, trip=True, rate_hz=250):
        for now in np.arange(0.1, t[-1] - 0.1, 0.02):
            tc = now - 0.01 * np.arange(9, -1, -1)
            ac, hc = np.interp(tc, t, a), np.interp(tc, t, hh)
            tf = np.array([now + 0.1])
            truth = np.array([np.interp(tf[0], t, a), np.interp(tf[0], t, hh)])
            f = model.forecast(tc, ac, hc, tf)
            u = model.unconditioned(tf)
            se["cond"] += (np.array([f.thigh_mean[0], f.height_mean[0]]) - truth) ** 2
            se["unc"] += (np.array([u.thigh_mean[0], u.height_mean[0]]) - truth) ** 2
            se["hold"] += (np.array([ac[-1], hc[-1]]) - truth) ** 2
            n += 1
    rmse = {k: np.sqrt(v / n) for k, v in se.items()}
    assert np.all(rmse["cond"] < rmse["unc"])
    assert rmse["cond"][0] < rmse["hold"][0]


def test_uses_at_most_ten_samples_and_fewer_work(model):
    tc = 0.02 + 0.01 * np.arange(15)
    mean, _ = model.joint(tc)
    y = mean + 0.01
    tf = np.linspace(0.2, 0.4, 5)
    f15 = model.forecast(tc, y[0], y[1], tf)
    f10 = model.forecast(tc[-10:], y[0, -10:], y[1, -10:], tf)
    assert f15.n_conditioning == 10
    np.testing.assert_array_equal(f15.thigh_mean, f10.thigh_mean)
    f1 = model.forecast(tc[-1:], y[0, -1:], y[1, -1:], tf)
    assert f1.n_conditioning == 1 and f1.finite()
    assert np.all(f1.height_std <= model.unconditioned(tf).height_std + 1e-12)


def test_bad_inputs_are_refused(model):
    with pytest.raises(ValueError, match="NaN"):
        model.forecast([0.1, 0.11], [0.1, np.nan], [0.9, 0.9], [0.2])
    with pytest.raises(ValueError, match="NaN"):
        model.forecast([0.1, 0.11], [0.1, 0.1], [0.9, 0.9], [np.inf])
    with pytest.raises(ValueError, match="length"):
        model.forecast([0.1, 0.11], [0.1], [0.9, 0.9], [0.2])


def test_validate_swings():
    good = (np.array([0.0, 0.1]), np.array([0.1, 0.2]), np.array([0.9, 0.9]))
    with pytest.raises(ValueError, match="at least 2"):
        validate_swings([good])
    with pytest.raises(ValueError, match="swing 1: .*increase"):
        validate_swings([good, (np.array([0.1, 0.1]), good[1], good[2])])
    with pytest.raises(ValueError, match="swing 0: .*same length"):
        validate_swings([(good[0], good[1][:1], good[2]), good])
    with pytest.raises(ValueError, match="NaN"):
        validate_swings([good, (good[0], np.array([np.nan, 0.0]), good[2])])


@pytest.mark.parametrize("n_train", [1_000, 10_000, 100_000])
def test_predictor_state_independent_of_training_size(n_train):
    M = 12
    rng = np.random.default_rng(n_train)
    x = rng.uniform(0, 0.5, n_train)
    z = np.linspace(0, 0.5, M)
    hyp = fitc.FitcHyper(1.0, 0.1, 0.05)
    posts = [fitc.posterior(x, np.sin(12 * x) + 0.1 * rng.standard_normal(n_train), z, hyp),
             fitc.posterior(x, 0.9 + 0.02 * np.cos(8 * x) + 0.005 * rng.standard_normal(n_train), z, hyp)]
    rq = RQParams(1e-3, 0.1, 1.0, 1e-6)
    hp = HipPredictor(OutputModel(posts[0], rq), OutputModel(posts[1], rq))
    sizes = {k: v.shape for k, v in hp.arrays().items()}
    assert sizes == {"_z": (2, M, 1), "_s2": (2, 1, 1), "_c": (2, 1, 1), "_GB": (2, M + 1, M),
                     "_off": (2, 1), "_a2": (2, 1, 1), "_rqc": (2, 1, 1), "_rqa": (2, 1, 1),
                     "_w2": (2, 1, 1), "_diag0": (2, 1)}
    f = hp.forecast(0.1 + 0.01 * np.arange(10), np.zeros(10), np.full(10, 0.9), np.linspace(0.2, 0.4, 9))
    assert f.thigh_mean.shape == (9,) and f.finite()


def test_white_floor_raises_only_and_weakens_conditioning(model):
    w_thigh = model.thigh.rq.white_variance
    same = model.with_white_floor(0.0, 0.0)
    assert same.thigh.rq.white_variance == w_thigh and same.height.rq == model.height.rq
    noisy = model.with_white_floor(0.02, 0.01)
    assert noisy.thigh.rq.white_variance == pytest.approx(max(w_thigh, 4e-4))
    assert noisy.height.rq.white_variance == pytest.approx(max(model.height.rq.white_variance, 1e-4))
    tc = 0.05 + 0.01 * np.arange(10)
    tf = np.array([0.16])
    mean_c, _ = model.joint(tc)
    u = model.unconditioned(tf)
    f0 = model.forecast(tc, mean_c[0] + 0.05, mean_c[1] + 0.02, tf)
    f1 = noisy.forecast(tc, mean_c[0] + 0.05, mean_c[1] + 0.02, tf)
    # noisier samples pull less and leave more spread
    assert 0 < f1.thigh_mean[0] - u.thigh_mean[0] < f0.thigh_mean[0] - u.thigh_mean[0]
    assert f1.thigh_std[0] > f0.thigh_std[0]
