"""FITC core: agreement with GPy, analytic gradients, training, and size-independence of prediction."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

from services.prediction import fitc


def _data(n=400, seed=1):
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(0.0, 0.5, n))
    y = 0.3 * np.sin(10 * x) + 0.05 * x + 0.02 * rng.standard_normal(n)
    return x, y


HYP = fitc.FitcHyper(variance=0.09, lengthscale=0.07, noise_variance=4e-4)
Z = np.linspace(0.0, 0.5, 10) + 0.003 * np.sin(np.arange(10))
XS = np.linspace(-0.05, 0.6, 37)   # also outside the data, where the variance grows back to s²


def _gpy_model(x, y, z, hyp):
    GPy = pytest.importorskip("GPy")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kern = GPy.kern.RBF(1, variance=hyp.variance, lengthscale=hyp.lengthscale)
        m = GPy.models.SparseGPRegression(x[:, None], y[:, None], kernel=kern, Z=z[:, None])
        m.Gaussian_noise.variance[:] = hyp.noise_variance
        # This GPy's SparseGPRegression takes no inference_method argument, so FITC is swapped in
        # and the posterior recomputed exactly once: GPy's FITC adds its jitter in place to the
        # kernel's cached K(Z), so every further recomputation adds another 1e-6 to K_uu.
        m.inference_method = GPy.inference.latent_function_inference.FITC()
        m.parameters_changed()
    assert type(m.inference_method).__name__ == "FITC"
    return m


def test_matches_gpy_fitc_mean_variance_covariance():
    x, y = _data()
    post = fitc.posterior(x, y, Z, HYP)
    m = _gpy_model(x, y, Z, HYP)
    mu_g, var_g = m.predict_noiseless(XS[:, None], full_cov=False)
    _, cov_g = m.predict_noiseless(XS[:, None], full_cov=True)
    _, var_gn = m.predict(XS[:, None])
    mu, var = post.predict(XS)
    _, cov = post.predict(XS, full_cov=True)
    _, var_n = post.predict(XS, include_noise=True)
    np.testing.assert_allclose(mu, mu_g[:, 0], rtol=1e-6, atol=1e-6 * np.abs(mu_g).max())
    np.testing.assert_allclose(var, var_g[:, 0], rtol=1e-6)
    np.testing.assert_allclose(var_n, var_gn[:, 0], rtol=1e-6)
    np.testing.assert_allclose(cov, cov_g, rtol=1e-6, atol=1e-6 * np.abs(np.diag(cov_g)).max())
    # the variance really varies (a constant would pass a loose test too)
    assert var.max() > 10 * var.min()


def test_matches_gpy_likelihood_and_gradients():
    x, y = _data()
    m = _gpy_model(x, y, Z, HYP)
    f, g = fitc.nlml_and_grad(x, y, Z, HYP, with_inducing=True)
    assert f == pytest.approx(-float(m.log_likelihood()), rel=1e-9)
    # GPy's gradient is of the log likelihood w.r.t. (Z, s², ℓ, σ²); ours is of the NLML w.r.t. logs.
    gg = -np.asarray(m.gradient)
    gz, (_, gl, gn) = gg[:len(Z)], gg[len(Z):]
    np.testing.assert_allclose(g[1:3], [gl * HYP.lengthscale, gn * HYP.noise_variance], rtol=1e-6)
    np.testing.assert_allclose(g[3:], gz, rtol=1e-6, atol=1e-8 * np.abs(gz).max())
    # Not ∂/∂s² against GPy: its in-place jitter (above) also lands in the cached K(Z) that its
    # kernel gradient reads, so GPy differentiates εI as if it scaled with s² (off by ε·tr dL/dK_uu).
    # The objectives agree to 1e-9, so check ours against central differences of that objective.
    e = 1e-5
    hi, lo = HYP.as_log(), HYP.as_log()
    hi[0] += e
    lo[0] -= e
    num = (fitc.nlml(x, y, Z, fitc.FitcHyper.from_log(hi)) - fitc.nlml(x, y, Z, fitc.FitcHyper.from_log(lo))) / (2 * e)
    assert g[0] == pytest.approx(num, rel=1e-6)


@pytest.mark.parametrize("chunk", [64, fitc.CHUNK])
def test_gradient_matches_finite_differences(monkeypatch, chunk):
    monkeypatch.setattr(fitc, "CHUNK", chunk)  # the blocked sums must not depend on the block size
    rng = np.random.default_rng(3)
    x = np.sort(rng.uniform(0, 1, 300))
    y = np.sin(6 * x) + 0.1 * rng.standard_normal(300)
    z = np.linspace(0, 1, 8) + 0.01 * rng.standard_normal(8)
    hyp = fitc.FitcHyper(0.8, 0.08, 0.02)
    f, g = fitc.nlml_and_grad(x, y, z, hyp, with_inducing=True)
    assert f == pytest.approx(fitc.nlml(x, y, z, hyp), rel=1e-12)
    p = np.concatenate([hyp.as_log(), z])
    e = 1e-5
    num = np.empty_like(p)
    for i in range(p.size):
        hi, lo = p.copy(), p.copy()
        hi[i] += e
        lo[i] -= e
        num[i] = (fitc.nlml(x, y, hi[3:], fitc.FitcHyper.from_log(hi[:3]))
                  - fitc.nlml(x, y, lo[3:], fitc.FitcHyper.from_log(lo[:3]))) / (2 * e)
    np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-6)


def test_nlml_matches_dense_formula():
    """The Woodbury/determinant-lemma form equals log N(y; 0, Q_ff + Λ) computed densely."""
    x, y = _data(200, seed=5)
    K = lambda a, b: fitc.se_kernel(a, b, HYP.variance, HYP.lengthscale)
    Kuu = K(Z, Z) + fitc.DEFAULT_JITTER * np.eye(len(Z))
    Q = K(Z, x).T @ np.linalg.solve(Kuu, K(Z, x))
    C = Q + np.diag(HYP.variance - np.diag(Q) + HYP.noise_variance)
    _, logdet = np.linalg.slogdet(C)
    dense = 0.5 * (logdet + y @ np.linalg.solve(C, y) + len(y) * np.log(2 * np.pi))
    assert fitc.nlml(x, y, Z, HYP) == pytest.approx(dense, rel=1e-9)


def test_training_recovers_noise_and_fits_function():
    rng = np.random.default_rng(7)
    x = rng.uniform(0, 0.5, 3000)
    sigma = 0.05
    y = 0.8 + 0.3 * np.sin(12 * x) + sigma * rng.standard_normal(x.size)
    res = fitc.train(x, y, 15)
    post = res.posterior
    noise_phys = post.hyper.noise_variance * post.scale ** 2
    assert noise_phys == pytest.approx(sigma ** 2, rel=0.15)
    xs = np.linspace(0.02, 0.48, 50)
    mu, var = post.predict(xs)
    assert np.max(np.abs(mu - (0.8 + 0.3 * np.sin(12 * xs)))) < 4 * sigma / np.sqrt(3000 / 15) + 5e-3
    assert np.all(var < sigma ** 2)   # the latent function is known far better than one sample


def test_training_with_inducing_inputs_improves_likelihood():
    x, y = _data(600, seed=11)
    fixed = fitc.train(x, y, 6, maxiter=100)
    moved = fitc.train(x, y, 6, optimize_inducing=True, maxiter=100,
                       init=fixed.posterior.hyper)
    assert moved.nlml < fixed.nlml - 1.0
    assert not np.allclose(moved.posterior.z, fixed.posterior.z)


def test_training_rejects_bad_data():
    with pytest.raises(ValueError, match="NaN"):
        fitc.train([0.0, 0.1, 0.2], [1.0, np.nan, 2.0], 3)
    with pytest.raises(ValueError, match="same length"):
        fitc.train([0.0, 0.1, 0.2], [1.0, 2.0], 3)


# ------------------------------------------------------------------ prediction cost vs N
@pytest.mark.parametrize("n_train", [1_000, 10_000, 100_000])
def test_prediction_touches_only_inducing_sized_arrays(monkeypatch, n_train):
    """Stored arrays and every kernel evaluated at prediction time are M-sized, whatever N is."""
    M = 20
    rng = np.random.default_rng(n_train)
    x = rng.uniform(0, 0.5, n_train)
    y = np.sin(12 * x) + 0.1 * rng.standard_normal(n_train)
    post = fitc.posterior(x, y, np.linspace(0, 0.5, M), fitc.FitcHyper(1.0, 0.1, 0.01))
    assert post.n_train == n_train
    shapes = {k: v.shape for k, v in post.arrays().items()}
    assert shapes == {"z": (M,), "Luu": (M, M), "L": (M, M), "gamma": (M,), "A": (M, M),
                      "C": (M, M), "beta": (M,)}
    # no attribute of the posterior holds anything of size N
    for v in vars(post).values():
        if isinstance(v, np.ndarray):
            assert v.size <= M * M
    seen = []
    real = fitc.se_kernel
    monkeypatch.setattr(fitc, "se_kernel", lambda a, b, s, l: seen.append((np.size(a), np.size(b))) or real(a, b, s, l))
    post.predict(np.linspace(0, 0.5, 7))
    post.predict(np.linspace(0, 0.5, 7), full_cov=True)
    assert seen and all(s in ((M, 7), (7, 7)) for s in seen)
