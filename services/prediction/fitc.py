"""FITC sparse Gaussian process regression in one input dimension (paper §II-B, ref. [23]).

This gives the μ_fitc and Σ_fitc of eq. 24 (the paper takes them from eq. 11 of [23]).

Snelson & Ghahramani's FITC ("fully independent training conditional") prior
replaces the GP covariance by ``Q_ff + diag(K_ff − Q_ff)`` with
``Q_ff = K_fu K_uu⁻¹ K_uf`` over M inducing inputs ``z``.  The paper uses it
because the cost of a prediction depends on M only, never on the training set
size N: everything a prediction needs is precomputed here into M-sized arrays
(:class:`FitcPosterior`).

Numerics follow the stable form of NOTES.md ("FITC prediction in a numerically
stable form"):

1. ``L_uu = chol(K_uu + εI)``, ``V = L_uu⁻¹ K_uf``;
2. ``ν = diag(K_ff) − colsum(V²) + σ²``;
3. ``B = I + V diag(1/ν) Vᵀ``, ``L = chol(B)``, ``γ = L⁻¹ V (y/ν)``;
4. at test points ``w = L_uu⁻¹ K_u*``;
5. mean ``μ* = wᵀ L⁻ᵀ γ``;
6. covariance ``Σ* = K** − wᵀw + (L⁻¹w)ᵀ(L⁻¹w)``.

The negative log marginal likelihood of ``y ~ N(0, Q_ff + Λ)``, ``Λ = diag(ν)``,
is (Woodbury and the matrix determinant lemma)

    NLML = ½ [Σ log ν + 2 Σ log diag L + Σ y²/ν − γᵀγ + N log 2π],

and its gradient is ``½ tr(G dC)`` with ``G = C⁻¹ − ααᵀ``, ``α = C⁻¹y``,
evaluated in O(N M²) without forming any N×N matrix (see :func:`nlml_and_grad`).

The kernel is the squared exponential (RBF) ``k(a, b) = s² exp(−(a−b)²/(2ℓ²))``.
Hyperparameters are optimised in log space: ``log s²``, ``log ℓ``, ``log σ²``,
optionally with the inducing inputs, by scipy's L-BFGS-B.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cholesky, solve_triangular
from scipy.optimize import minimize

LOG_2PI = float(np.log(2.0 * np.pi))
DEFAULT_JITTER = 1e-6  # the same constant GPy's FITC adds to K_uu, so the two agree


def se_kernel(a: np.ndarray, b: np.ndarray, variance: float, lengthscale: float) -> np.ndarray:
    """Squared-exponential kernel matrix ``k(a_i, b_j)`` for 1-D inputs."""
    d = np.subtract.outer(np.asarray(a, float), np.asarray(b, float))
    return variance * np.exp(-0.5 * (d / lengthscale) ** 2)


@dataclass(frozen=True)
class FitcHyper:
    """Hyperparameters in the GP's (normalised) output units."""
    variance: float        # s², kernel signal variance
    lengthscale: float     # ℓ, in input units (swing time, s)
    noise_variance: float  # σ², Gaussian observation noise

    def as_log(self) -> np.ndarray:
        return np.log([self.variance, self.lengthscale, self.noise_variance])

    @classmethod
    def from_log(cls, v) -> "FitcHyper":
        e = np.exp(np.asarray(v, float))
        return cls(float(e[0]), float(e[1]), float(e[2]))


CHUNK = 8192  # training points per block: keeps the M×chunk temporaries in cache


def _pass1(x, y, z, hyp: FitcHyper, jitter: float):
    """Steps 1–3 of the stable form, accumulated over blocks of N (nothing N×M is kept).

    Returns ``(Kuu_k, Luu, Ainv, L, gamma, sum log ν, Σ y²/ν, b = V Λ⁻¹ y, B)``.
    """
    s2, ell, sn2 = hyp.variance, hyp.lengthscale, hyp.noise_variance
    M = len(z)
    Kuu_k = se_kernel(z, z, s2, ell)
    Luu = cholesky(Kuu_k + jitter * np.eye(M), lower=True)
    Ainv = solve_triangular(Luu, np.eye(M), lower=True)
    c = -0.5 / (ell * ell)
    B = np.eye(M)
    b = np.zeros(M)
    slog = syy = 0.0
    for i in range(0, len(x), CHUNK):
        V, nu, _, _ = _block(x[i:i + CHUNK], z, s2, c, sn2, Ainv)
        yb = y[i:i + CHUNK]
        Vn = V / nu
        B += Vn @ V.T
        b += Vn @ yb
        slog += float(np.sum(np.log(nu)))
        syy += float(np.sum(yb * yb / nu))
    L = cholesky(B, lower=True)
    gamma = solve_triangular(L, b, lower=True)
    return Kuu_k, Luu, Ainv, L, gamma, slog, syy, b, B


def _block(xb, z, s2, c, sn2, Ainv):
    """K_uf, V = L_uu⁻¹ K_uf and ν for one block; E = −(z − x)²/(2ℓ²) is kept for dK/dℓ."""
    E = np.subtract.outer(z, xb)
    E *= E
    E *= c
    Kuf = np.exp(E)
    Kuf *= s2
    V = Ainv @ Kuf
    nu = s2 + sn2 - np.einsum("mn,mn->n", V, V)
    if not np.all(nu > 0):
        raise np.linalg.LinAlgError("FITC: non-positive effective noise (ill-conditioned inducing inputs)")
    return V, nu, Kuf, E


def nlml(x, y, z, hyp: FitcHyper, jitter: float = DEFAULT_JITTER) -> float:
    """FITC negative log marginal likelihood of zero-mean targets ``y`` at inputs ``x``."""
    x, y, z = (np.asarray(a, float).ravel() for a in (x, y, z))
    _, _, _, L, gamma, slog, syy, _, _ = _pass1(x, y, z, hyp, jitter)
    return float(0.5 * (slog + 2.0 * np.sum(np.log(np.diag(L))) + syy - gamma @ gamma + len(y) * LOG_2PI))


def nlml_and_grad(x, y, z, hyp: FitcHyper, jitter: float = DEFAULT_JITTER,
                  with_inducing: bool = False) -> tuple[float, np.ndarray]:
    """NLML and its analytic gradient w.r.t. ``(log s², log ℓ, log σ²[, z_1..z_M])``.

    With ``C = Q_ff + Λ`` and ``G = C⁻¹ − ααᵀ`` (α = C⁻¹y) the gradient is
    ``½ tr(G dC)``.  C's diagonal is ``diag K_ff + σ²`` whatever Q is, so the
    Q-part of the derivative sees ``G̃ = G − Diag(g)``, ``g = diag G``:

        dNLML = Σ P ⊙ dK_uf − ½ Σ R ⊙ dK_uu + ½ Σ g ⊙ (d diag K_ff + dσ²),

    with ``P = K_uu⁻¹ K_uf G̃`` (M×N) and ``R = P K_fu K_uu⁻¹`` (M×M).  Using
    ``K_uf C⁻¹ = L_uu B⁻¹ V Λ⁻¹`` and ``V Λ⁻¹ Vᵀ = B − I``:

        P = L_uu⁻ᵀ [B⁻¹VΛ⁻¹ − (Vα)αᵀ − V diag(g)],   Vα = VΛ⁻¹y − (B − I) L⁻ᵀγ,
        R = L_uu⁻ᵀ (Q Vᵀ) L_uu⁻¹  (Q the bracket above).

    Every term is a sum over training points, so both passes run over blocks
    of N: memory is O(M·CHUNK) and the cost O(N M²).
    """
    x, y, z = (np.asarray(a, float).ravel() for a in (x, y, z))
    s2, ell, sn2 = hyp.variance, hyp.lengthscale, hyp.noise_variance
    M = len(z)
    Kuu_k, Luu, Ainv, L, gamma, slog, syy, b, B = _pass1(x, y, z, hyp, jitter)
    f = 0.5 * (slog + 2.0 * np.sum(np.log(np.diag(L))) + syy - gamma @ gamma + len(y) * LOG_2PI)

    Linv = solve_triangular(L, np.eye(M), lower=True)
    cvec = Linv.T @ gamma                       # L⁻ᵀ γ
    Valpha = b - (B - np.eye(M)) @ cvec         # V α
    LtL = Linv.T @ Linv                         # B⁻¹
    c = -0.5 / (ell * ell)
    QVt = np.zeros((M, M))
    sum_pk = sum_pke = sum_g = 0.0
    pk_rows = np.zeros(M)
    pk_x = np.zeros(M)
    for i in range(0, len(x), CHUNK):
        xb, yb = x[i:i + CHUNK], y[i:i + CHUNK]
        V, nu, Kuf, E = _block(xb, z, s2, c, sn2, Ainv)
        Vn = V / nu
        alpha = yb / nu - Vn.T @ cvec
        T1 = Linv @ Vn
        g = 1.0 / nu - np.einsum("mn,mn->n", T1, T1) - alpha * alpha   # diag(C⁻¹) − α²
        Q = LtL @ Vn
        Q -= np.outer(Valpha, alpha)
        Q -= V * g
        QVt += Q @ V.T
        PK = Ainv.T @ Q
        PK *= Kuf
        sum_pk += float(np.sum(PK))
        sum_pke += float(np.einsum("mn,mn->", PK, E))
        sum_g += float(np.sum(g))
        if with_inducing:
            pk_rows += PK.sum(axis=1)
            pk_x += PK @ xb
    R = Ainv.T @ QVt @ Ainv
    R = 0.5 * (R + R.T)  # symmetric in exact arithmetic
    RK = R * Kuu_k
    Duu = np.subtract.outer(z, z)
    inv_l2 = 1.0 / (ell * ell)
    # dK/dlog ℓ = K ⊙ D²/ℓ² = −2 K ⊙ E
    d_logs2 = sum_pk - 0.5 * float(np.sum(RK)) + 0.5 * sum_g * s2
    d_logl = -2.0 * sum_pke - 0.5 * float(np.sum(RK * Duu * Duu)) * inv_l2
    d_logn = 0.5 * sum_g * sn2
    grad = np.array([d_logs2, d_logl, d_logn])
    if with_inducing:
        # dK_uf[m, i]/dz_m = −K_uf (z_m − x_i)/ℓ²; K_uu changes in row and column m (hence no ½).
        gz = -inv_l2 * (z * pk_rows - pk_x) + inv_l2 * np.sum(RK * Duu, axis=1)
        grad = np.concatenate([grad, gz])
    return float(f), grad


@dataclass(frozen=True)
class FitcPosterior:
    """Everything a FITC prediction needs: only M-sized arrays, independent of N.

    Targets are modelled as ``y = offset + scale · f`` with f the GP in normalised
    units; predictions are returned in the original units.
    """
    hyper: FitcHyper
    z: np.ndarray          # (M,) inducing inputs
    Luu: np.ndarray        # (M, M) chol(K_uu + εI), lower
    L: np.ndarray          # (M, M) chol(B), lower
    gamma: np.ndarray      # (M,)
    jitter: float = DEFAULT_JITTER
    offset: float = 0.0
    scale: float = 1.0
    n_train: int = 0       # provenance only; nothing N-sized is stored

    def __post_init__(self):
        # One memory layout whatever produced the factors (scipy returns Fortran order, a model
        # file C order), so a saved and reloaded model predicts bit-for-bit the same.
        for name in ("z", "Luu", "L", "gamma"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=float))
        # Explicit triangular inverses make a prediction two small matmuls (steps 4–6):
        # w = A k, u = C k with A = L_uu⁻¹ and C = L⁻¹ L_uu⁻¹; mean = βᵀk with β = L_uu⁻ᵀ L⁻ᵀ γ.
        M = len(self.z)
        A = solve_triangular(self.Luu, np.eye(M), lower=True)
        C = solve_triangular(self.L, A, lower=True)
        beta = solve_triangular(self.Luu, solve_triangular(self.L, self.gamma, lower=True, trans="T"),
                                lower=True, trans="T")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "beta", beta)

    @property
    def n_inducing(self) -> int:
        return len(self.z)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every stored array (for the scaling test and the model file)."""
        return {"z": self.z, "Luu": self.Luu, "L": self.L, "gamma": self.gamma,
                "A": self.A, "C": self.C, "beta": self.beta}

    def predict(self, xs, full_cov: bool = False, include_noise: bool = False):
        """Predictive mean and variance (or full covariance) at ``xs`` (steps 4–6).

        ``include_noise`` adds σ² (the distribution of a new observation rather than of f).
        """
        xs = np.asarray(xs, float).ravel()
        h = self.hyper
        Kus = se_kernel(self.z, xs, h.variance, h.lengthscale)
        w = self.A @ Kus
        u = self.C @ Kus
        mean = self.offset + self.scale * (self.beta @ Kus)
        s2 = self.scale ** 2
        if full_cov:
            cov = se_kernel(xs, xs, h.variance, h.lengthscale) - w.T @ w + u.T @ u
            if include_noise:
                cov = cov + h.noise_variance * np.eye(len(xs))
            return mean, s2 * cov
        var = h.variance - np.einsum("mn,mn->n", w, w) + np.einsum("mn,mn->n", u, u)
        if include_noise:
            var = var + h.noise_variance
        return mean, s2 * np.maximum(var, 0.0)


def posterior(x, y, z, hyp: FitcHyper, jitter: float = DEFAULT_JITTER,
              offset: float = 0.0, scale: float = 1.0) -> FitcPosterior:
    """Condition FITC on data ``y`` (original units; normalised with ``offset`` and ``scale``)."""
    x, y, z = (np.asarray(a, float).ravel() for a in (x, y, z))
    yn = (y - offset) / scale
    _, Luu, _, L, gamma, _, _, _, _ = _pass1(x, yn, z, hyp, jitter)
    return FitcPosterior(hyp, z.copy(), Luu, L, gamma, jitter, float(offset), float(scale), len(x))


@dataclass(frozen=True)
class FitResult:
    posterior: FitcPosterior
    nlml: float
    iterations: int
    evaluations: int
    converged: bool
    message: str


def train(x, y, n_inducing: int = 25, *, optimize_inducing: bool = False, maxiter: int = 200,
          max_opt_points: int | None = None, seed: int = 0, jitter: float = DEFAULT_JITTER,
          init: FitcHyper | None = None) -> FitResult:
    """Fit FITC hyperparameters by L-BFGS-B on the NLML with analytic gradients, then condition.

    Targets are normalised to zero mean and unit variance first, so the bounds
    and the jitter are relative.  The inducing inputs start evenly spaced over
    the input range.  ``max_opt_points``: optimise the hyperparameters on a
    seeded random subset of that many points (the posterior always uses all).
    """
    x = np.asarray(x, float).ravel()
    y = np.asarray(y, float).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError("FITC: x and y must be 1-D arrays of the same length ≥ 2")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("FITC: training data contains NaN or inf")
    if n_inducing < 2:
        raise ValueError("FITC: need at least 2 inducing inputs")
    offset = float(np.mean(y))
    scale = float(np.std(y)) or 1.0
    yn = (y - offset) / scale
    lo, hi = float(x.min()), float(x.max())
    span = max(hi - lo, 1e-3)
    z0 = np.linspace(lo, hi, n_inducing)
    xo, yo = x, yn
    if max_opt_points is not None and x.size > max_opt_points:
        idx = np.sort(np.random.default_rng(seed).choice(x.size, max_opt_points, replace=False))
        xo, yo = x[idx], yn[idx]
    h0 = init or FitcHyper(1.0, span / 8.0, 0.1)
    p0 = h0.as_log()
    bounds = [(np.log(1e-3), np.log(1e3)), (np.log(span / 500.0), np.log(span * 10.0)),
              (np.log(1e-8), np.log(10.0))]
    if optimize_inducing:
        p0 = np.concatenate([p0, z0])
        bounds += [(lo, hi)] * n_inducing
    p0 = np.clip(p0, [b[0] for b in bounds], [b[1] for b in bounds])

    def fun(p):
        zz = p[3:] if optimize_inducing else z0
        try:
            return nlml_and_grad(xo, yo, zz, FitcHyper.from_log(p[:3]), jitter, optimize_inducing)
        except np.linalg.LinAlgError:
            # an ill-conditioned trial point: tell L-BFGS-B to back off rather than crash
            return 1e300, np.zeros_like(p)

    res = minimize(fun, p0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": maxiter, "ftol": 1e-12, "gtol": 1e-6})
    hyp = FitcHyper.from_log(res.x[:3])
    z = np.sort(res.x[3:]) if optimize_inducing else z0
    post = posterior(x, y, z, hyp, jitter, offset, scale)
    return FitResult(post, float(res.fun), int(res.nit), int(res.nfev), bool(res.success), str(res.message))
