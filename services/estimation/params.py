"""Configuration keys of the estimation service (the EKF of paper section II-A).

The σ defaults were fitted by ``swingsafe tune-ekf`` on a simulated minimum-jerk
recording and checked on recordings of other seeds.

Noise keys are the paper's σ_ω, σ_a, σ_ℓ, σ_f (eqs. 2, 14, 15); ``tune-ekf``
fits them together with the LIDAR mounting corrections.  The mounting keys are
*corrections* on top of ``leg.lidar_*`` so that the EKF's calibration never
moves the simulated sensor itself.
"""
from services.common.config import Param

_S = "estimation"

PARAMS = [
    # noises (eqs. 2, 14, 15)
    Param("ekf.sigma_gyro_rps", 0.054, "rad/s", "σ_ω: gyro noise std in the process noise Q (eq. 2)",
          1e-5, 5.0, tunable=True, service=_S),
    Param("ekf.sigma_accel_mps2", 0.15, "m/s²", "σ_a: accelerometer noise std, in Q (eq. 2) and, divided by g, "
          "the tilt-direction noise of eq. 8 (eqs. 14-15)", 1e-4, 20.0, tunable=True, service=_S),
    Param("ekf.sigma_lidar_m", 0.0054, "m", "σ_ℓ: LIDAR range noise std (eqs. 14-15)", 1e-5, 1.0,
          tunable=True, service=_S),
    Param("ekf.sigma_foot_m", 0.001, "m", "σ_f: stance toe position noise std (eq. 15)", 1e-5, 0.5,
          tunable=True, service=_S),
    Param("ekf.accel_dyn_gain", 2.0, "", "tilt noise grows by this × |‖a‖ − g| (m/s²) so swing dynamics "
          "do not corrupt the tilt (eq. 8)", 0.0, 100.0, tunable=True, service=_S),
    Param("ekf.accel_gyro_gain", 1.0, "m/s² per rad/s", "tilt noise grows by this × ‖ω‖ (centripetal and "
          "tangential thigh acceleration, eq. 8)", 0.0, 100.0, tunable=True, service=_S),
    Param("ekf.accel_corr_time_s", 0.05, "s", "correlation time of the thigh's own acceleration: the tilt "
          "noise of eq. 8 is scaled by sqrt(τ/Δt)", 0.0, 10.0, tunable=True, service=_S),
    # sensor use and validity
    Param("ekf.use_lidar", True, "", "apply the LIDAR update (eq. 10)", tunable=True, service=_S),
    Param("ekf.lidar_min_m", 0.05, "m", "LIDAR ranges below this are rejected", 0.0, 5.0, tunable=True, service=_S),
    Param("ekf.lidar_max_m", 3.0, "m", "LIDAR ranges above this are rejected", 0.1, 20.0, tunable=True, service=_S),
    Param("ekf.lidar_rpy_corr_deg", [0.0, 0.0, 0.0], "deg", "calibration added to leg.lidar_rpy_deg in the "
          "EKF's model (fitted by tune-ekf)", -30.0, 30.0, service=_S),
    Param("ekf.lidar_offset_corr_m", [0.0, 0.0, 0.0], "m", "calibration added to leg.lidar_offset_m in the "
          "EKF's model, i.e. to the LIDAR-to-IMU translation (fitted by tune-ekf)", -0.1, 0.1, service=_S),
    Param("ekf.gyro_range_dps", 2000.0, "deg/s", "gyro full scale; |ω| at or above it is flagged saturated",
          100.0, 10000.0, service=_S),
    Param("ekf.accel_range_mps2", 156.9, "m/s²", "accelerometer full scale (16 g); |a| at or above it is "
          "flagged saturated", 20.0, 2000.0, service=_S),
    # stance (eqs. 12, 15, 18)
    Param("ekf.stance_source", "load", "", "stance from the load cell (|F_z| with hysteresis) or from "
          "gait/events", choices=("load", "events"), service=_S),
    Param("ekf.load_on_n", 80.0, "N", "stance starts when |F_z| rises above this", 1.0, 2000.0,
          tunable=True, service=_S),
    Param("ekf.load_off_n", 30.0, "N", "stance ends when |F_z| falls below this", 0.5, 2000.0,
          tunable=True, service=_S),
    Param("ekf.toe_delay_s", 0.2, "s", "the stance toe pseudo-measurement starts this long after stance "
          "onset (thesis: 200 ms)", 0.0, 1.0, tunable=True, service=_S),
    Param("ekf.min_swing_s", 0.1, "s", "a swing shorter than this is a load dip within one stance: the stance "
          "(and its toe pseudo-measurement) carries on", 0.0, 1.0, tunable=True, service=_S),
    Param("ekf.projection_solver", "kkt", "", "inequality case of the projection QP (eqs. 21-23): exact "
          "closed-form active-set enumeration with piqp as fallback, or piqp always",
          choices=("kkt", "piqp"), tunable=True, service=_S),
    Param("ekf.kernel", "compiled", "", "the EKF's implementation: the compiled kernel (numba, one call per sensor "
          "batch) or the plain numpy reference it is tested against", choices=("compiled", "reference"), service=_S),
    Param("ekf.impact_sigma_v_mps", 0.5, "m/s", "velocity std added at each stance onset (landing impact "
          "beyond the IMU's bandwidth/range); 0 = the paper's filter", 0.0, 5.0, tunable=True, service=_S),
    # robustness
    Param("ekf.gate_accel", 21.1, "χ²", "Mahalanobis gate of the tilt innovation (3 dof; 21.1 = p 1e-4)",
          1.0, 1e6, tunable=True, service=_S),
    Param("ekf.gate_lidar", 15.1, "χ²", "Mahalanobis gate of the LIDAR innovation (1 dof; 15.1 = p 1e-4)",
          1.0, 1e6, tunable=True, service=_S),
    Param("ekf.gate_toe", 60.0, "χ²", "Mahalanobis gate of the stance toe innovation (3 dof)",
          1.0, 1e8, tunable=True, service=_S),
    Param("ekf.max_pos_std_m", 1.0, "m", "a position std above this means the filter diverged", 0.01, 100.0,
          service=_S),
    Param("ekf.max_consecutive_rejections", 300, "samples", "this many gated innovations in a row of one "
          "sensor mean the filter diverged", 5, 100000, service=_S),
    Param("ekf.init_sigma_tilt_deg", 5.0, "deg", "initial orientation std", 0.01, 90.0, service=_S),
    Param("ekf.init_sigma_pos_m", 0.05, "m", "initial position std", 1e-4, 10.0, service=_S),
    Param("ekf.init_sigma_vel_mps", 0.2, "m/s", "initial velocity std", 1e-4, 10.0, service=_S),
]
