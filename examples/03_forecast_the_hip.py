"""Train the swing-phase hip predictor and forecast the rest of a swing.

A FITC sparse Gaussian process per output (paper section II-B) maps swing time to the thigh angle
and the hip height; conditioned on the latest samples of the current swing it forecasts the rest,
with a standard deviation the planner turns into a clearance margin.

    python examples/03_forecast_the_hip.py
"""
import numpy as np

from services.prediction.hip_predictor import HipPredictor
from services.prediction.synth import synthetic_swings


def main() -> dict:
    # training swings: normal walking and swings with a hip drop (trip elicitation)
    # (a small model, so the example runs in seconds; `swingsafe train-gp` trains on recordings)
    train = synthetic_swings(6, seed=1, rate_hz=200.0) + synthetic_swings(6, seed=2, rate_hz=200.0, trip=True)
    pred = HipPredictor.fit(train, n_inducing=15, seed=0, maxiter=30)
    # a swing the model has not seen: condition on its last 10 samples (every 10 ms) before t = 0.15 s
    t, thigh, hip = synthetic_swings(1, seed=3, trip=True, rate_hz=1000.0)[0]
    now = 0.15
    cond = np.searchsorted(t, now - 0.01 * np.arange(9, -1, -1))
    future = np.linspace(now + 0.01, t[-1], 20)
    fc = pred.forecast(t[cond], thigh[cond], hip[cond], future)
    true_hip = np.interp(future, t, hip)
    err_mm = float(np.sqrt(np.mean((fc.height_mean - true_hip) ** 2)) * 1000.0)
    print(f"forecast from t = {now:.2f} s to {future[-1]:.2f} s: hip height RMSE {err_mm:.1f} mm, "
          f"predicted std {1000 * float(np.mean(fc.height_std)):.1f} mm on average")
    return {"hip_rmse_mm": err_mm, "forecast": fc}


if __name__ == "__main__":
    main()
