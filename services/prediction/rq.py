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
vectors, each independently ``N(0, K_rq + diag(v_fitc(t)) + σ_w² I)``, where
``v_fitc`` is the FITC latent variance at the grid times (fixed) and σ_w² is a
white term for measurement noise and sub-10 ms wiggles (it keeps Σ_cc of eq. 26
well conditioned).  The optimiser is L-BFGS-B in log space with the analytic
gradient ``½ Σ tr((m K⁻¹ − K⁻¹ S K⁻¹) dK)``; swings that cover the same grid
indices share one covariance, so they are grouped and ``S = Σ r rᵀ``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import minimize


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
class ResidualSet:
    """Residual vectors grouped by the grid indices they cover."""
    dt: float
    groups: tuple[tuple[int, int, np.ndarray, np.ndarray], ...]  # (k0, n, S = Σ r rᵀ, latent var at the grid)
    counts: tuple[int, ...]      # residual vectors summed into each S
    n_vectors: int
    n_values: int


def group_residuals(residuals: list[tuple[int, np.ndarray]], latent_var, dt: float) -> ResidualSet:
    """``residuals``: (k0, r) with r sampled at ``(k0 + j)·dt``; ``latent_var(t)`` → FITC latent variance."""
    acc: dict[tuple[int, int], list] = {}
    for k0, r in residuals:
        r = np.asarray(r, float)
        if r.size < 2:
            continue
        key = (int(k0), r.size)
        e = acc.setdefault(key, [np.zeros((r.size, r.size)), 0])
        e[0] += np.outer(r, r)
        e[1] += 1
    if not acc:
        raise ValueError("RQ fit: no residual vector with at least 2 samples")
    groups, counts = [], []
    for (k0, n), (S, m) in sorted(acc.items()):
        t = (k0 + np.arange(n)) * dt
        groups.append((k0, n, S, np.asarray(latent_var(t), float)))
        counts.append(m)
    nv = sum(counts)
    return ResidualSet(dt, tuple(groups), tuple(counts), nv, sum(n * m for (_, n, _, _), m in zip(groups, counts)))


def nll_and_grad(logp: np.ndarray, rs: ResidualSet) -> tuple[float, np.ndarray]:
    """Negative log likelihood of the residual set and its gradient w.r.t. log (a², ℓ, α, σ_w²)."""
    a2, ell, alpha, w2 = np.exp(logp)
    f = 0.0
    g = np.zeros(4)
    for ((k0, n, S, v), m) in zip(rs.groups, rs.counts):
        lag = np.arange(n) * rs.dt
        tau2 = np.subtract.outer(lag, lag) ** 2
        K, dKs = _rq_and_grads(tau2, a2, ell, alpha)
        C = K + np.diag(v + w2)
        cf = cho_factor(C, lower=True)
        Ci = cho_solve(cf, np.eye(n))
        logdet = 2.0 * np.sum(np.log(np.diag(cf[0])))
        CiS = Ci @ S
        f += 0.5 * (np.trace(CiS) + m * logdet + m * n * np.log(2 * np.pi))
        W = m * Ci - CiS @ Ci          # ½ tr(W dK)
        for i, dK in enumerate(dKs):
            g[i] += 0.5 * np.sum(W * dK)
        g[3] += 0.5 * np.trace(W) * w2
    return float(f), g


def fit_rq(rs: ResidualSet, maxiter: int = 200) -> tuple[RQParams, float]:
    """Maximum-likelihood RQ parameters (in the residuals' units) and the final NLL."""
    tot = sum(np.trace(S) for (_, _, S, _) in rs.groups)
    var = max(tot / rs.n_values, 1e-300)
    p0 = np.log([0.9 * var, 0.1, 1.0, 0.01 * var])
    bounds = [(np.log(var * 1e-6), np.log(var * 1e3)), (np.log(0.005), np.log(5.0)),
              (np.log(0.02), np.log(1e3)), (np.log(var * 1e-8), np.log(var * 10.0))]

    def fun(p):
        try:
            return nll_and_grad(p, rs)
        except np.linalg.LinAlgError:
            return 1e300, np.zeros(4)

    res = minimize(fun, p0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": maxiter, "ftol": 1e-12, "gtol": 1e-8})
    a2, ell, alpha, w2 = (float(v) for v in np.exp(res.x))
    return RQParams(a2, ell, alpha, w2), float(res.fun)
