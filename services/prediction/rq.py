"""The rational-quadratic correlation term of eq. 24 and how its parameters are fitted.

Eq. 24 forms the joint distribution of a swing's completed and future samples as
``N(μ_fitc, Σ_fitc + K(t, t))``.  The FITC GP is trained on many swings at
once, so its latent covariance Σ_fitc only says how well the *mean* trajectory
is known; the swing-to-swing deviation from that mean, which is smooth in time
and is what makes conditioning on the last samples informative, is carried by
the rational-quadratic kernel [19]

    K(τ) = a² (1 + τ² / (2 α ℓ²))^(−α),   τ = t − t'.

**Fitting method.**  Each training swing's residual ``r = y − μ_fitc`` is
resampled at the conditioning rate (100 Hz) on the grid ``t_k = k / rate``.
The parameters ``(a², ℓ, α, σ_w²)`` maximise the likelihood of all residual
vectors, each independently ``N(0, Σ_fitc(t, t) + K_rq + σ_w² I)`` — the same
joint as eq. 24 uses — where ``Σ_fitc`` is the FITC latent predictive
covariance at the grid times (fixed, full: it is smooth in time, and treating
it as diagonal would let it stand in for the white term) and σ_w² is a white
term for measurement noise and sub-10 ms wiggles.  σ_w² has a floor of 1e-6 of
the residual variance: with none, ten samples 10 ms apart under a smooth kernel
make Σ_cc of eq. 26 nearly singular and the forecast a wild extrapolation.  The optimiser is L-BFGS-B in log space with the analytic
gradient ``½ Σ tr((m K⁻¹ − K⁻¹ S K⁻¹) dK)``; swings that cover the same grid
indices share one covariance, so they are grouped and ``S = Σ r rᵀ``, and swings that start at the same grid index share one
Cholesky factor (see :func:`nll_and_grad`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cholesky, solve_triangular
from scipy.optimize import minimize

LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class RQParams:
    """RQ correlation and white measurement noise, in the output's physical units (rad² or m²)."""
    variance: float        # a²
    lengthscale: float     # ℓ, s
    alpha: float           # α, shape (α → ∞ is the squared exponential)
    white_variance: float  # σ_w², on the measured (conditioning) samples only

    def scaled(self, s2: float) -> "RQParams":
        return RQParams(self.variance * s2, self.lengthscale, self.alpha, self.white_variance * s2)


def rq_kernel(a, b, p: RQParams) -> np.ndarray:
    """``K(a_i, b_j)`` of the RQ term (no white noise)."""
    d = np.subtract.outer(np.asarray(a, float), np.asarray(b, float))
    return p.variance * (1.0 + d * d / (2.0 * p.alpha * p.lengthscale ** 2)) ** (-p.alpha)


def _rq_and_grads(tau2: np.ndarray, a2: float, ell: float, alpha: float):
    """K and dK/d(log a², log ℓ, log α) on squared lags ``tau2``."""
    u = 1.0 + tau2 / (2.0 * alpha * ell * ell)
    K = a2 * u ** (-alpha)
    d_a = K
    d_l = K / u * tau2 / (ell * ell)                                  # a² u^(−α−1) τ²/ℓ²
    d_al = K * (-alpha * np.log(u) + tau2 / (2.0 * ell * ell * u))
    return K, (d_a, d_l, d_al)


@dataclass(frozen=True)
class Family:
    """Residual vectors that start at the same grid index k0: their covariances are leading
    blocks of one matrix, so one Cholesky factor (and its triangular inverse) serves them all."""
    k0: int
    latent: np.ndarray                  # Σ_fitc at (k0 + j)·dt, j < n_max
    blocks: tuple[tuple[int, np.ndarray, int], ...]   # (n, S = Σ r rᵀ over vectors of length n, count)


@dataclass(frozen=True)
class ResidualSet:
    dt: float
    families: tuple[Family, ...]
    n_vectors: int
    n_values: int
    total_ss: float                     # Σ ‖r‖², for the initial guess and the bounds


def group_residuals(residuals: list[tuple[int, np.ndarray]], latent_cov, dt: float) -> ResidualSet:
    """``residuals``: (k0, r) with r sampled at ``(k0 + j)·dt``; ``latent_cov(t)`` → FITC latent covariance."""
    acc: dict[int, dict[int, list]] = {}
    for k0, r in residuals:
        r = np.asarray(r, float)
        if r.size < 2:
            continue
        e = acc.setdefault(int(k0), {}).setdefault(r.size, [np.zeros((r.size, r.size)), 0])
        e[0] += np.outer(r, r)
        e[1] += 1
    if not acc:
        raise ValueError("RQ fit: no residual vector with at least 2 samples")
    fams = []
    nv = nval = 0
    ss = 0.0
    for k0, by_n in sorted(acc.items()):
        n_max = max(by_n)
        lat = np.asarray(latent_cov((k0 + np.arange(n_max)) * dt), float)
        blocks = tuple((n, S, m) for n, (S, m) in sorted(by_n.items()))
        fams.append(Family(k0, lat, blocks))
        nv += sum(m for _, _, m in blocks)
        nval += sum(n * m for n, _, m in blocks)
        ss += sum(float(np.trace(S)) for _, S, _ in blocks)
    return ResidualSet(dt, tuple(fams), nv, nval, ss)


def nll_and_grad(logp: np.ndarray, rs: ResidualSet) -> tuple[float, np.ndarray]:
    """Negative log likelihood of the residual set and its gradient w.r.t. log (a², ℓ, α, σ_w²).

    Per block of length n (count m, scatter S): ``½[tr(C⁻¹S) + m log|C| + m n log 2π]``;
    its gradient ``½ tr(W dC)`` with ``W = m C⁻¹ − C⁻¹ S C⁻¹``.  The leading n×n block of
    chol(C_max)⁻¹ is chol(C_n)⁻¹, and every dC_n is a leading block of dC_max, so the Ws
    are summed into one matrix and each derivative costs one elementwise product.
    """
    a2, ell, alpha, w2 = np.exp(logp)
    f = 0.0
    g = np.zeros(4)
    for fam in rs.families:
        N = fam.latent.shape[0]
        lag = np.arange(N) * rs.dt
        tau2 = np.subtract.outer(lag, lag) ** 2
        K, dKs = _rq_and_grads(tau2, a2, ell, alpha)
        C = K + fam.latent
        C[np.diag_indices(N)] += w2
        L = cholesky(C, lower=True)
        Li = solve_triangular(L, np.eye(N), lower=True)
        logd = np.cumsum(np.log(np.diag(L)))
        Wsum = np.zeros((N, N))
        for n, S, m in fam.blocks:
            Lin = Li[:n, :n]
            Ci = Lin.T @ Lin
            CiS = Ci @ S
            f += 0.5 * (np.trace(CiS) + m * 2.0 * logd[n - 1] + m * n * LOG_2PI)
            Wsum[:n, :n] += m * Ci - CiS @ Ci
        for i, dK in enumerate(dKs):
            g[i] += 0.5 * np.sum(Wsum * dK)
        g[3] += 0.5 * np.trace(Wsum) * w2
    return float(f), g


def fit_rq(rs: ResidualSet, maxiter: int = 200) -> tuple[RQParams, float]:
    """Maximum-likelihood RQ parameters (in the residuals' units) and the final NLL."""
    var = max(rs.total_ss / rs.n_values, 1e-300)
    p0 = np.log([0.9 * var, 0.1, 1.0, 0.01 * var])
    bounds = [(np.log(var * 1e-6), np.log(var * 1e3)), (np.log(0.005), np.log(5.0)),
              (np.log(0.02), np.log(1e3)), (np.log(var * 1e-6), np.log(var * 10.0))]

    def fun(p):
        try:
            return nll_and_grad(p, rs)
        except np.linalg.LinAlgError:
            return 1e300, np.zeros(4)

    res = minimize(fun, p0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": maxiter, "ftol": 1e-12, "gtol": 1e-8})
    a2, ell, alpha, w2 = (float(v) for v in np.exp(res.x))
    return RQParams(a2, ell, alpha, w2), float(res.fun)
