"""HipPredictor: conditioned forecasts of thigh angle and hip height over the rest of a swing (§II-B).

Two FITC GPs (:mod:`services.prediction.fitc`) map swing time s to the thigh
angle (rad) and the hip height (m).  For one swing, the joint distribution of
the completed samples c and the future samples f is (eqs. 24–25)

    P(y_c, y_f) = N(μ_fitc, Σ_fitc + K_rq(t, t) [+ σ_w² I on c]),

with Σ_fitc the FITC latent predictive covariance, K_rq the rational-quadratic
correlation fitted from the training swings' residuals
(:mod:`services.prediction.rq`), and σ_w² the white measurement noise, which
only the measured samples carry.  The forecast is the conditional (eq. 26 with
the sign erratum of NOTES.md)

    μ_f|c = μ_f + Σ_fc Σ_cc⁻¹ (y_c − μ_c),
    var_f|c = diag(Σ_ff) − diag(Σ_fc Σ_cc⁻¹ Σ_cf),

on at most the last 10 measured samples.  Only the diagonal of Σ_ff is needed,
and both outputs are computed together as stacked (2, …) arrays, so a forecast
is a fixed, small number of vectorised numpy calls on M- and
(n_c + n_f)-sized arrays whatever the training set size.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.prediction import fitc
from services.prediction.rq import RQParams, fit_rq, group_residuals

OUTPUTS = ("thigh_angle_rad", "hip_height_m")
MAX_CONDITIONING = 10


@dataclass(frozen=True)
class Forecast:
    """Conditional mean and std at ``t_s`` (swing time, s); radians and metres."""
    t_s: np.ndarray
    thigh_mean: np.ndarray
    thigh_std: np.ndarray
    height_mean: np.ndarray
    height_std: np.ndarray
    n_conditioning: int
    height_prior: np.ndarray | None = None   # the unconditioned mean (the planner's persistence model)

    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.thigh_mean)) and np.all(np.isfinite(self.thigh_std))
                    and np.all(np.isfinite(self.height_mean)) and np.all(np.isfinite(self.height_std)))


@dataclass(frozen=True)
class OutputModel:
    """One output: its FITC posterior and its RQ correlation (physical units)."""
    gp: fitc.FitcPosterior
    rq: RQParams


@dataclass
class HipPredictor:
    thigh: OutputModel
    height: OutputModel
    rate_hz: float = 100.0                     # conditioning grid the RQ term was fitted on
    info: dict = field(default_factory=dict)   # fit statistics (swings, samples, NLML, timings)

    def __post_init__(self) -> None:
        g1, g2 = self.thigh.gp, self.height.gp
        if g1.n_inducing != g2.n_inducing:
            raise ValueError("HipPredictor: both outputs need the same number of inducing inputs")
        M = g1.n_inducing
        gps = (g1, g2)
        rqs = (self.thigh.rq, self.height.rq)
        # Stacked constants in physical units.  With K in physical units (s²·scale²) the FITC
        # covariance K** − wᵀw + uᵀu of steps 4–6 is K** + Kᵀ G K with G = (CᵀC − AᵀA)/scale², and
        # the mean is offset + (β/scale)ᵀ K; stacking [G; βᵀ/scale] makes both one matmul per call.
        self._z = np.stack([g.z for g in gps])[:, :, None]                                  # (2, M, 1)
        self._s2 = np.array([g.hyper.variance * g.scale ** 2 for g in gps])[:, None, None]   # (2, 1, 1)
        self._c = np.array([-0.5 / g.hyper.lengthscale ** 2 for g in gps])[:, None, None]
        G = [(g.C.T @ g.C - g.A.T @ g.A) / g.scale ** 2 for g in gps]
        self._GB = np.stack([np.vstack([0.5 * (Gi + Gi.T), g.beta[None, :] / g.scale])
                             for Gi, g in zip(G, gps)])                                     # (2, M+1, M)
        self._off = np.array([g.offset for g in gps])[:, None]                              # (2, 1)
        self._a2 = np.array([r.variance for r in rqs])[:, None, None]
        self._rqc = np.array([1.0 / (2.0 * r.alpha * r.lengthscale ** 2) for r in rqs])[:, None, None]
        self._rqa = np.array([-r.alpha for r in rqs])[:, None, None]
        w2 = np.array([r.white_variance for r in rqs])[:, None, None]
        self._w2 = w2
        self._diag0 = (self._s2 + self._a2)[:, :, 0]                                         # (2, 1)
        self._M = M
        self._w2eye = {n: w2 * np.eye(n) for n in range(1, MAX_CONDITIONING + 1)}

    # ------------------------------------------------------------ stored sizes
    def arrays(self) -> dict[str, np.ndarray]:
        """Every array a forecast reads (the scaling test checks none grows with N)."""
        return {k: v for k, v in vars(self).items() if isinstance(v, np.ndarray)}

    @property
    def n_inducing(self) -> int:
        return self.thigh.gp.n_inducing

    # ------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, swings, n_inducing: int = 25, *, optimize_inducing: bool = False,
            rate_hz: float = 100.0, seed: int = 0, maxiter: int = 200,
            max_opt_points: int | None = None) -> "HipPredictor":
        """Train both GPs on ``swings`` = [(t_s, thigh_rad, hip_height_m), …], then the RQ terms.

        ``seed`` only matters with ``max_opt_points`` (the seeded subset the
        hyperparameters are optimised on); the fit is otherwise deterministic.
        """
        swings = validate_swings(swings)
        t = np.concatenate([s[0] for s in swings])
        info: dict = {"swings": len(swings), "samples": int(t.size), "n_inducing": n_inducing}
        outs = []
        for j, name in enumerate(OUTPUTS):
            y = np.concatenate([s[1 + j] for s in swings])
            res = fitc.train(t, y, n_inducing, optimize_inducing=optimize_inducing, maxiter=maxiter,
                             max_opt_points=max_opt_points, seed=seed)
            post = res.posterior
            dt = 1.0 / rate_hz
            resid = []
            for s in swings:
                k0 = int(np.ceil(s[0][0] * rate_hz - 1e-9))
                k1 = int(np.floor(s[0][-1] * rate_hz + 1e-9))
                if k1 - k0 < 1:
                    continue
                tg = np.arange(k0, k1 + 1) * dt
                yg = np.interp(tg, s[0], s[1 + j])
                resid.append((k0, (yg - post.predict(tg)[0]) / post.scale))
            rs = group_residuals(resid, lambda tt: post.predict(tt, full_cov=True)[1] / post.scale ** 2, dt)
            rqp, rq_nll = fit_rq(rs, maxiter=maxiter)
            outs.append(OutputModel(post, rqp.scaled(post.scale ** 2)))
            info[name] = {"fitc_nlml": res.nlml, "fitc_iterations": res.iterations,
                          "fitc_converged": res.converged, "rq_nll": rq_nll,
                          "rq_vectors": rs.n_vectors}
        return cls(outs[0], outs[1], rate_hz=rate_hz, info=info)

    # ------------------------------------------------------------ the joint of eq. 24
    def joint(self, t_s, measured: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Mean (2, n) and covariance (2, n, n) of one swing's samples at ``t_s`` (eqs. 24–25).

        ``measured`` adds the white measurement noise σ_w² (what a sensor would read).
        """
        t = np.asarray(t_s, float).ravel()
        mean, cov = [], []
        for om in (self.thigh, self.height):
            m, c = om.gp.predict(t, full_cov=True)
            d = np.subtract.outer(t, t) ** 2
            c = c + om.rq.variance * (1.0 + d / (2 * om.rq.alpha * om.rq.lengthscale ** 2)) ** (-om.rq.alpha)
            if measured:
                c = c + om.rq.white_variance * np.eye(t.size)
            mean.append(m)
            cov.append(c)
        return np.stack(mean), np.stack(cov)

    # ------------------------------------------------------------ the forecast of eq. 26
    def forecast(self, cond_t_s, cond_thigh_rad, cond_height_m, future_t_s) -> Forecast:
        """Conditional mean and std at ``future_t_s`` given the measured samples (eq. 26, erratum sign).

        Uses the last ``MAX_CONDITIONING`` conditioning samples if more are given;
        with none it returns the unconditioned GP forecast.
        """
        tf = np.asarray(future_t_s, dtype=float).ravel()
        tc = np.asarray(cond_t_s, dtype=float).ravel()[-MAX_CONDITIONING:]
        nc = tc.size
        ya = np.asarray(cond_thigh_rad, dtype=float).ravel()[-MAX_CONDITIONING:]
        yh = np.asarray(cond_height_m, dtype=float).ravel()[-MAX_CONDITIONING:]
        if ya.size != nc or yh.size != nc:
            raise ValueError("forecast: conditioning times and values differ in length")
        yc = np.stack([ya, yh]) if nc else None
        tj = np.concatenate([tc, tf]) if nc else tf
        if not np.all(np.isfinite(tj)) or (nc and not np.all(np.isfinite(yc))):
            raise ValueError("forecast: NaN or inf in the conditioning samples or sample times")

        M = self._M
        d = self._z - tj                                   # (2, M, n)
        Kut = np.exp(self._c * (d * d)) * self._s2
        GK = self._GB @ Kut                                # (2, M+1, n): G K, then the mean row
        mean = GK[:, M, :] + self._off                     # (2, n)
        if nc == 0:
            var = self._diag0 + (Kut * GK[:, :M, :]).sum(axis=1)
            return self._pack(tf, mean, var, 0, mean[1])
        # rows of the joint covariance (eq. 25) for the conditioning samples against every sample
        lag2 = np.subtract.outer(tc, tj) ** 2              # (nc, n)
        Sc = (np.exp(self._c * lag2) * self._s2
              + self._a2 * (1.0 + self._rqc * lag2) ** self._rqa
              + Kut[:, :, :nc].transpose(0, 2, 1) @ GK[:, :M, :])      # (2, nc, n)
        Scf = Sc[:, :, nc:]
        rhs = np.concatenate([Scf, (yc - mean[:, :nc])[:, :, None]], axis=2)
        X = np.linalg.solve(Sc[:, :, :nc] + self._w2eye[nc], rhs)    # Σ_cc⁻¹ [Σ_cf | y_c − μ_c]
        mf = mean[:, nc:] + (X[:, None, :, -1] @ Scf)[:, 0, :]
        var = (self._diag0 + (Kut[:, :, nc:] * GK[:, :M, nc:]).sum(axis=1)
               - (Scf * X[:, :, :-1]).sum(axis=1))
        return self._pack(tf, mf, var, nc, mean[1, nc:])

    @staticmethod
    def _pack(tf, mean, var, nc, height_prior) -> Forecast:
        std = np.sqrt(np.maximum(var, 0.0))
        return Forecast(tf, mean[0], std[0], mean[1], std[1], nc, height_prior)

    def unconditioned(self, future_t_s) -> Forecast:
        return self.forecast((), (), (), future_t_s)

    def with_white_floor(self, thigh_std_rad: float, height_std_m: float) -> "HipPredictor":
        """The same model with σ_w raised to at least these measurement-noise levels.

        A model trained on noise-free poses (the sim's truth) fits σ_w near zero and
        then treats every wiggle of a noisy estimate as signal; the floor tells it how
        noisy the conditioning samples really are.  Never lowers a fitted σ_w.
        """
        def floor(om: OutputModel, std: float) -> OutputModel:
            r = om.rq
            w = max(r.white_variance, float(std) ** 2)
            return OutputModel(om.gp, RQParams(r.variance, r.lengthscale, r.alpha, w))
        return HipPredictor(floor(self.thigh, thigh_std_rad), floor(self.height, height_std_m),
                            rate_hz=self.rate_hz, info=self.info)


def validate_swings(swings) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Check training swings: three equal-length finite arrays, increasing swing time ≥ 0."""
    out = []
    for i, s in enumerate(swings):
        try:
            t, a, h = (np.asarray(v, float).ravel() for v in s)
        except (TypeError, ValueError):
            raise ValueError(f"swing {i}: expected (t_s, thigh_rad, hip_height_m) arrays") from None
        if not (t.size == a.size == h.size) or t.size < 2:
            raise ValueError(f"swing {i}: arrays must have the same length ≥ 2")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a)) and np.all(np.isfinite(h))):
            raise ValueError(f"swing {i}: NaN or inf in the samples")
        if t[0] < 0 or np.any(np.diff(t) <= 0):
            raise ValueError(f"swing {i}: swing time must start ≥ 0 and increase")
        out.append((t, a, h))
    if len(out) < 2:
        raise ValueError(f"need at least 2 training swings, got {len(out)}")
    return out
