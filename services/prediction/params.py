"""Configuration keys of the prediction service (``gp.*``): training, conditioning, the node."""
from services.common.config import Param

P = "prediction"

PARAMS = [
    # training (train-gp)
    Param("gp.n_inducing", 25, "", "FITC inducing inputs per output (the thesis used 25 and 100)", 4, 200, service=P),
    Param("gp.optimize_inducing", False, "", "also optimise the inducing inputs (else evenly spaced over swing time)",
          service=P),
    Param("gp.maxiter", 200, "", "L-BFGS-B iterations at most, per fit", 10, 5000, service=P),
    # 20k samples pin three hyperparameters as well as 100k do (on 100k synthetic samples the full-data optimum
    # was 1 nat better out of 1.4e5) at a fifth of the cost; the posterior always uses every sample.
    Param("gp.max_opt_points", 20000, "", "optimise hyperparameters on a seeded subset of this many samples (0: all)",
          0, 10_000_000, service=P),
    Param("gp.seed", 0, "", "seed of that subset", 0, 2 ** 31 - 1, service=P),
    Param("gp.min_swing_samples", 20, "", "a training swing with fewer pose samples is skipped", 2, 10_000, service=P),
    # conditioning (eqs. 24-26)
    Param("gp.condition_rate_hz", 100.0, "Hz", "conditioning sample rate and forecast rate in swing, rig time",
          20.0, 500.0, service=P),
    Param("gp.max_conditioning", 10, "", "condition on at most this many of the last measured samples",
          1, 10, tunable=True, service=P),
    # Measurement-noise floor of the conditioning samples (σ_w of eq. 24), applied by the service and eval-gp.
    # Defaults: from the EKF's estimate − truth error in swing on a simulated reactive session: the std of
    # its 10 ms increments, as white noise per sample.
    Param("gp.min_white_std_deg", 0.2, "deg", "thigh-angle noise of a conditioning sample, at least",
          0.0, 5.0, tunable=True, service=P),
    Param("gp.min_white_std_mm", 1.5, "mm", "hip-height noise of a conditioning sample, at least",
          0.0, 20.0, tunable=True, service=P),
    # prediction node
    Param("gp.model_path", "", "", "GP model file from `swingsafe train-gp` (empty: no model, nothing published)",
          service=P),
    Param("gp.horizon_samples", 20, "", "forecast sample times from now to the expected end of swing", 2, 100,
          tunable=True, service=P),
    Param("gp.min_horizon_s", 0.05, "s", "forecast at least this far ahead when the swing outlasts its expected end",
          0.01, 0.5, tunable=True, service=P),
    Param("gp.stale_after_ms", 20.0, "ms", "a pose gap longer than this (rig time) marks the forecast stale",
          1.0, 500.0, tunable=True, service=P),
    Param("gp.pose_source", "auto", "", "auto: estimate/leg, truth/leg only until an estimate is seen; "
          "estimate: never truth; truth: the sim's truth only", choices=("auto", "estimate", "truth"), service=P),
]
