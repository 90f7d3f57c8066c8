"""Record a short simulated session, then estimate the leg from its sensors with the EKF.

The EKF (paper section II-A) fuses the thigh IMU, the 1-D LIDAR and the joint encoders (eqs. 1-15)
and projects its estimate onto the stance constraints (eqs. 16-23).  The recording comes from the
batch mode (the same nodes as the live lab, in lockstep in one process); the estimate is scored
against the rig's ground truth, re-expressed in the true step frame.

    python examples/02_estimate_a_recording.py
"""
import tempfile
from pathlib import Path

from services.acquisition.simulate_cmd import simulate
from services.common import mcap_io
from services.common.config import Config
from services.estimation.offline import heel_toe_rmse_mm, reestimate

SENSORS = ["sensors/imu", "sensors/lidar", "sensors/joints", "sensors/load", "gait/events"]


def main(seconds: float = 8.0) -> dict:
    cfg = Config()
    cfg.set("rig.controller", "minjerk")          # no GP model needed for the baseline controller
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "session.mcap"
        simulate(cfg, seconds / 60.0, rec, progress=False)
        msgs = list(mcap_io.read_messages(rec, topics=SENSORS + ["truth/leg"]))
    sensors = [m for m in msgs if m[1] != "truth/leg"]
    truth = [m[2] for m in msgs if m[1] == "truth/leg"]
    out = {}
    for use_lidar in (True, False):               # the paper's Fig. 2: with and without the LIDAR update
        c = cfg.copy()
        c.set("ekf.use_lidar", use_lidar)
        est = reestimate(sensors, c)
        out["with_lidar" if use_lidar else "without_lidar"] = heel_toe_rmse_mm(est, truth)
        print(f"EKF {'with' if use_lidar else 'without'} LIDAR: {len(est)} estimates, "
              f"heel/toe RMSE in swing {out['with_lidar' if use_lidar else 'without_lidar']:.1f} mm")
    return out


if __name__ == "__main__":
    main()
