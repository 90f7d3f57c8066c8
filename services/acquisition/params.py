"""Configuration keys of the acquisition service: the user, trip elicitation, the rig and its sensors.

Sensor defaults are documented in :mod:`services.acquisition.sensors` (YEI 3-Space IMU,
SICK OD1000 LIDAR, Renishaw RESOLUTE / Netzer DS-25 encoders, pylon load cell); rig
defaults in :mod:`services.acquisition.rig`; elicitation in
:mod:`services.acquisition.trip_elicitation`.
"""
from services.common.config import Param
from schemas import resolution as RES

A = "acquisition"

PARAMS = [
    # session
    Param("rig.seed", 0, "", "seed of every random draw of the rig (user, elicitation, sensors, A/B)", 0, 2**31 - 1, service=A),
    Param("rig.controller", "minjerk", "", "swing controller: minjerk, reactive, or ab (random per swing, chosen in stance)",
          choices=("minjerk", "reactive", "ab"), service=A),
    Param("acquisition.source", "sim", "", "sim: the pybullet rig; replay: publish a recording's rig topics; "
          "osl: an Open Source Leg (services/acquisition/osl, deploy/REAL_LEG.md)",
          choices=("sim", "replay", "osl"), service=A),
    Param("acquisition.replay_file", "", "", "MCAP recording to replay when acquisition.source = replay", service=A),
    Param("acquisition.plan_stale_ms", 30.0, "ms", "a reactive swing without a plan newer than this falls back to minimum jerk",
          5.0, 500.0, tunable=True, service=A),
    # user gait
    Param("gait.user_gait_csv", "", "", "user-gait CSV (ARCHITECTURE.md format); empty = the calibrated default user", service=A),
    Param("gait.coefficients_file", "", "", "gait model JSON; empty = services/acquisition/default_gait.json", service=A),
    Param("gait.speed_m_s", 1.25, "m/s", "walking speed of the default user (scales cadence and amplitude)", 0.5, 2.0, service=A),
    Param("gait.variability", 1.0, "", "multiplies the calibrated stride-to-stride standard deviations", 0.0, 5.0, service=A),
    Param("gait.fit", True, "", "fit the rig to a user-gait CSV (services/acquisition/gait_fit.py: thigh offset, leg lengths, "
          "swing timing, knee peak) wherever the configuration leaves those keys at their defaults", service=A),
    Param("gait.tune_baseline", True, "", "gait.fit also searches the minimum-jerk profile (knee peak and its time, "
          "when the knee extends, ankle peak and its time, swing rule) for the largest worst-stride clearance on the "
          "user's strides (services/acquisition/baseline_tune.py); false: the thesis' shape, knee peak only (issue 14)",
          service=A),
    Param("gait.thigh_offset_deg", 0.0, "deg", "added to a user-gait CSV's thigh angle (the recording's IMU mounting "
          "offset; fitted by gait.fit)", -30.0, 30.0, service=A),
    # trip elicitation
    Param("trip.enabled", False, "", "lower the hip on every swing (the paper's trip-elicitation protocol)", service=A),
    Param("trip.depth_mean_m", 0.030, "m", "mean hip drop depth", 0.0, 0.15, tunable=True, service=A),
    Param("trip.depth_sd_m", 0.010, "m", "standard deviation of the drop depth", 0.0, 0.1, tunable=True, service=A),
    Param("trip.depth_max_m", 0.08, "m", "largest drop", 0.0, 0.2, service=A),
    Param("trip.onset_frac", [0.10, 0.45], "", "drop onset, uniform range, fraction of the user's swing", 0.0, 1.0, service=A),
    Param("trip.fall_s", [0.06, 0.12], "s", "time to reach the full drop, uniform range", 0.01, 1.0, service=A),
    Param("trip.hold_frac", [0.15, 0.60], "", "time at full depth, uniform range, fraction of the swing", 0.0, 2.0, service=A),
    Param("trip.recovery_s", [0.08, 0.20], "s", "time to come back up, uniform range", 0.01, 1.0, service=A),
    # rig
    Param("rig.knee_kp", 300.0, "N·m/rad", "knee PD stiffness", 10.0, 2000.0, tunable=True, service=A),
    Param("rig.knee_kd", 6.0, "N·m·s/rad", "knee PD damping", 0.0, 100.0, tunable=True, service=A),
    Param("rig.ankle_kp", 250.0, "N·m/rad", "ankle PD stiffness", 10.0, 2000.0, tunable=True, service=A),
    Param("rig.ankle_kd", 4.0, "N·m·s/rad", "ankle PD damping", 0.0, 100.0, tunable=True, service=A),
    Param("rig.knee_torque_nm", 120.0, "N·m", "knee actuator torque limit", 5.0, 500.0, service=A),
    Param("rig.ankle_torque_nm", 150.0, "N·m", "ankle actuator torque limit", 5.0, 500.0, service=A),
    Param("rig.knee_vel_rad_s", 12.0, "rad/s", "knee actuator velocity limit", 1.0, 40.0, service=A),
    Param("rig.ankle_vel_rad_s", 8.0, "rad/s", "ankle actuator velocity limit", 1.0, 40.0, service=A),
    Param("rig.body_mass_kg", 75.0, "kg", "user body mass (stance ground reaction force)", 30.0, 200.0, service=A),
    Param("rig.friction", 0.8, "", "foot–ground friction coefficient", 0.05, 2.0, service=A),
    Param("rig.landing_window_frac", 0.75, "", "contact after this fraction of the user's swing is the landing, before it a scuff",
          0.3, 1.0, service=A),
    Param("rig.heel_preload_m", 0.008, "m", "terminal-swing fitting: heel this far below ground at the user's heel strike",
          0.0, 0.05, service=A),
    Param("rig.impact_s", 0.06, "s", "heel-strike impact: the hip's swing velocity meets the planted leg's over this time "
          "(heel cushion and socket compliance); 0 = instantaneous", 0.0, 0.2, service=A),
    Param("rig.midstance_knee_deg", 5.0, "deg", "knee flexion assumed at the user's mid-stance when fitting the leg length",
          0.0, 30.0, service=A),
    Param("rig.terminal_swing_frac", 0.4, "", "fraction of swing over which the user lowers the pelvis to meet the ground",
          0.1, 0.9, service=A),
    Param("rig.loading_s", 0.15, "s", "heel (or toe) rocker to foot flat after landing", 0.02, 0.3, service=A),
    Param("rig.loading_knee_deg", 12.0, "deg", "stance knee set-point: loading-response flexion", 0.0, 40.0, service=A),
    Param("rig.loading_knee_s", 0.20, "s", "time from landing to the loading-response knee set-point", 0.02, 0.5, service=A),
    Param("rig.stance_knee_reg_m_per_rad", 0.3, "m/rad", "stance knee: weight of the set-point against matching the "
          "user's hip height (larger = stiffer, smoother)", 0.01, 10.0, service=A),
    Param("rig.toeoff_ankle_deg", -10.0, "deg", "ankle push-off angle at toe-off", -30.0, 10.0, service=A),
    Param("rig.heel_rise_frac", 0.40, "", "fraction of stance from heel rise to toe-off", 0.1, 0.7, service=A),
    Param("rig.double_support_s", 0.10, "s", "load share ramps at each end of stance", 0.01, 0.3, service=A),
    Param("rig.catch_s", 0.04, "s", "a contact before the landing window lasting this long ends the swing (a catch)",
          0.005, 0.5, service=A),
    Param("rig.contact_force_n", 1.0, "N", "foot–ground normal force that counts as contact", 0.01, 50.0, service=A),
    # sensors
    Param("sensors.imu.gyro_noise_dps", 0.5, "deg/s", "gyro white noise per 1 kHz sample (rms)", 0.0, 20.0, service=A),
    Param("sensors.imu.gyro_bias_init_dps", 0.2, "deg/s", "initial gyro bias (rms)", 0.0, 10.0, service=A),
    Param("sensors.imu.gyro_bias_rw_dps_sqrt_s", 0.01, "deg/s/√s", "gyro bias random walk", 0.0, 1.0, service=A),
    Param("sensors.imu.gyro_range_dps", 2000.0, "deg/s", "gyro range (saturation)", 1.0, 5000.0, service=A),
    Param("sensors.imu.accel_noise_m_s2", 0.08, "m/s²", "accelerometer white noise per sample (rms)", 0.0, 5.0, service=A),
    Param("sensors.imu.accel_bias_init_m_s2", 0.02, "m/s²", "initial accelerometer bias (rms)", 0.0, 2.0, service=A),
    Param("sensors.imu.accel_bias_rw_m_s2_sqrt_s", 0.001, "m/s²/√s", "accelerometer bias random walk", 0.0, 1.0, service=A),
    Param("sensors.imu.accel_range_g", 8.0, "g", "accelerometer range (saturation)", 0.1, 32.0, service=A),
    Param("sensors.imu.word_bits", RES.IMU_WORD_BITS, "bit", "IMU output word: gyro and accelerometer read whole "
          "LSBs of 2·range/2^bits (16 bits over ±2000 °/s: 0.061 °/s; schemas/resolution.py)", 8, 32, service=A),
    Param("sensors.lidar.noise_m", 0.002, "m", "LIDAR range noise (rms)", 0.0, 0.1, service=A),
    Param("sensors.lidar.min_m", 0.05, "m", "LIDAR minimum range", 0.0, 1.0, service=A),
    Param("sensors.lidar.max_m", 6.0, "m", "LIDAR maximum range", 0.1, 20.0, service=A),
    Param("sensors.lidar.dropout", 0.002, "", "probability of a dropped LIDAR sample", 0.0, 1.0, service=A),
    Param("sensors.lidar.step_m", RES.LIDAR_STEP_M, "m", "LIDAR output step: ranges are whole steps "
          "(schemas/resolution.py)", 1e-5, 0.05, service=A),
    Param("sensors.encoder.knee_bits", RES.ENCODER_BITS, "bit", "knee encoder counts a turn, as bits (AS5048B: 14, "
          "0.022°; schemas/resolution.py)", 8, 32, service=A),
    Param("sensors.encoder.ankle_bits", RES.ENCODER_BITS, "bit", "ankle encoder counts a turn, as bits (AS5048B: 14)",
          8, 32, service=A),
    Param("sensors.encoder.velocity_cutoff_hz", 150.0, "Hz", "low-pass of the differentiated encoder velocity", 1.0, 500.0, service=A),
    Param("sensors.load.noise_n", 1.5, "N", "load cell noise per axis (rms)", 0.0, 50.0, service=A),
    Param("sensors.load.range_n", 3000.0, "N", "load cell range", 100.0, 20000.0, service=A),
    Param("sensors.load.adc_bits", RES.LOAD_ADC_BITS, "bit", "load cell ADC: forces are whole LSBs of 2·range/2^bits "
          "(16 bits over ±3000 N: 0.092 N; schemas/resolution.py)", 8, 32, service=A),
    Param("sensors.fault.nan_rate", 0.0, "", "fault injection: probability per sample and stream of a NaN", 0.0, 1.0, service=A),
]

# The Open Source Leg (acquisition.source = osl): devices, the leg's calibration, its safety.
# A leg's TOML (deploy/leg.example.toml) sets these with its leg.* geometry.
PARAMS += [
    # devices
    Param("osl.offline", False, "", "build every SDK device with offline=True (no hardware; the offline lab test)", service=A),
    Param("osl.offline_feed", "", "", "offline: an .npz of device readings per tick (services/acquisition/osl/feed.py) fed "
          "to the offline devices; empty = the SDK's offline constants (a leg at rest)", service=A),
    Param("osl.offline_feed_wait", "", "", "offline: the feed starts once these lab services (comma-separated) have "
          "been heard, so that the lab sees the recording from its first sample; empty = at once", service=A),
    Param("osl.offline_command_log", "", "", "offline: write what the SDK actuators received, and each tick's wall "
          "time, to this .npz when the source stops (the offline lab test checks units, limits and timing)", service=A),
    Param("osl.dephy_firmware", "7.2.0", "", "Dephy actuator firmware version (DephyActuator firmware_version)", service=A),
    Param("osl.knee_port", "/dev/ttyACM0", "", "knee actuator serial port", service=A),
    Param("osl.ankle_port", "/dev/ttyACM1", "", "ankle actuator serial port", service=A),
    Param("osl.knee_gear_ratio", 41.4999, "", "knee transmission ratio (OSL v2: 9 × 83/18)", 1.0, 500.0, service=A),
    Param("osl.ankle_gear_ratio", 41.4999, "", "ankle transmission ratio", 1.0, 500.0, service=A),
    Param("osl.encoder_bus", "/dev/i2c-1", "", "I2C bus of the AS5048B joint encoders", service=A),
    Param("osl.knee_encoder_a1", False, "", "knee AS5048B address pin A1", service=A),
    Param("osl.knee_encoder_a2", False, "", "knee AS5048B address pin A2", service=A),
    Param("osl.ankle_encoder_a1", True, "", "ankle AS5048B address pin A1", service=A),
    Param("osl.ankle_encoder_a2", False, "", "ankle AS5048B address pin A2", service=A),
    Param("osl.imu", "bno055", "", "thigh IMU: bno055 (I2C) or lord (Lord Microstrain over USB; see REAL_LEG.md)",
          choices=("bno055", "lord"), service=A),
    Param("osl.imu_address", 40, "", "BNO055 I2C address", 0, 127, service=A),
    Param("osl.imu_port", "/dev/ttyUSB0", "", "Lord Microstrain serial port", service=A),
    Param("osl.loadcell_bus", 1, "", "I2C bus of the Dephy load-cell amplifier", 0, 16, service=A),
    Param("osl.loadcell_matrix", [1.0 if i % 7 == 0 else 0.0 for i in range(36)], "",
          "load cell 6×6 calibration matrix, row-major (from the load cell's calibration sheet)", -1e6, 1e6, service=A),
    Param("osl.loadcell_signs", [1.0, 1.0, 1.0], "", "load cell fx, fy, fz → the ground's force on the foot (±1 each)",
          -1.0, 1.0, service=A),
    Param("osl.lidar", "lidarlite_v3hp", "", "thigh range sensor: lidarlite_v3hp (I2C) or none",
          choices=("lidarlite_v3hp", "none"), service=A),
    Param("osl.lidar_bus", 1, "", "I2C bus of the range sensor", 0, 16, service=A),
    Param("osl.lidar_address", 98, "", "range sensor I2C address (LIDAR-Lite: 0x62 = 98)", 0, 127, service=A),
    # calibration (swingsafe calibrate --source osl)
    Param("osl.knee_encoder_sign", 1.0, "", "knee = sign × (encoder − zero): +1 or −1", -1.0, 1.0, service=A),
    Param("osl.knee_encoder_zero_deg", 0.0, "deg", "knee encoder reading at 0° of knee flexion", -360.0, 360.0, service=A),
    Param("osl.ankle_encoder_sign", 1.0, "", "ankle = sign × (encoder − zero): +1 or −1", -1.0, 1.0, service=A),
    Param("osl.ankle_encoder_zero_deg", 0.0, "deg", "ankle encoder reading at 0° of dorsiflexion", -360.0, 360.0, service=A),
    Param("osl.standing_knee_deg", 0.0, "deg", "calibration: the knee angle of the standing trial (a straight knee)",
          -10.0, 30.0, service=A),
    Param("osl.standing_ankle_deg", 0.0, "deg", "calibration: the ankle angle of the standing trial (foot flat, shank "
          "vertical)", -20.0, 20.0, service=A),
    Param("osl.standing_thigh_deg", 0.0, "deg", "calibration: the thigh's angle from vertical in the standing trial",
          -20.0, 20.0, service=A),
    # gait phase (services/acquisition/osl/phase.py)
    Param("osl.stance_on_n", 80.0, "N", "stance once the force on the foot exceeds this", 1.0, 2000.0, service=A),
    Param("osl.stance_off_n", 40.0, "N", "swing once it falls below this (hysteresis)", 0.5, 2000.0, service=A),
    Param("osl.phase_debounce_ms", 4.0, "ms", "a phase change must hold this long", 0.0, 50.0, service=A),
    Param("osl.anchor_ms", 150.0, "ms", "stance_anchor (foot flat) this long after the landing", 10.0, 500.0, service=A),
    Param("osl.velocity_cutoff_hz", 150.0, "Hz", "low-pass of the differentiated joint encoders", 1.0, 500.0, service=A),
    # control and safety (services/acquisition/osl/safety.py)
    Param("osl.knee_stiffness_nm_per_rad", 150.0, "N·m/rad", "swing impedance stiffness, knee", 0.0, 1000.0, tunable=True, service=A),
    Param("osl.knee_damping_nms_per_rad", 4.0, "N·m·s/rad", "swing impedance damping, knee", 0.0, 50.0, tunable=True, service=A),
    Param("osl.ankle_stiffness_nm_per_rad", 200.0, "N·m/rad", "swing impedance stiffness, ankle", 0.0, 1000.0, tunable=True, service=A),
    Param("osl.ankle_damping_nms_per_rad", 3.0, "N·m·s/rad", "swing impedance damping, ankle", 0.0, 50.0, tunable=True, service=A),
    Param("osl.stance_knee_stiffness_nm_per_rad", 250.0, "N·m/rad", "stance impedance stiffness, knee", 0.0, 1000.0, tunable=True, service=A),
    Param("osl.stance_ankle_stiffness_nm_per_rad", 300.0, "N·m/rad", "stance impedance stiffness, ankle", 0.0, 1000.0, tunable=True, service=A),
    Param("osl.stance_knee_deg", 5.0, "deg", "stance impedance set-point, knee", 0.0, 30.0, tunable=True, service=A),
    Param("osl.stance_ankle_deg", 0.0, "deg", "stance impedance set-point, ankle", -20.0, 20.0, tunable=True, service=A),
    Param("osl.safe_stiffness_nm_per_rad", 10.0, "N·m/rad", "the safe impedance (e-stop, lost lab, sensor fault): stiffness",
          0.0, 100.0, service=A),
    Param("osl.safe_damping_nms_per_rad", 2.0, "N·m·s/rad", "the safe impedance: damping", 0.0, 20.0, service=A),
    Param("osl.knee_torque_limit_nm", 60.0, "N·m", "largest torque the knee impedance may ask for (set-point clamp)",
          1.0, 200.0, service=A),
    Param("osl.ankle_torque_limit_nm", 100.0, "N·m", "largest torque the ankle impedance may ask for", 1.0, 200.0, service=A),
    Param("osl.knee_current_limit_a", 20.0, "A", "knee motor current above this is a fault (hold)", 0.5, 60.0, service=A),
    Param("osl.ankle_current_limit_a", 25.0, "A", "ankle motor current above this is a fault (hold)", 0.5, 60.0, service=A),
    Param("osl.estimate_stale_ms", 40.0, "ms", "a swing without an estimate newer than this runs the minimum-jerk swing",
          5.0, 500.0, service=A),
    Param("osl.lab_timeout_ms", 100.0, "ms", "nothing from the lab (estimates, plans, heartbeats) for this long: passive "
          "impedance hold", 20.0, 2000.0, service=A),
    Param("osl.lab_recover_ms", 500.0, "ms", "the lab heard again for this long, and in stance: walking again",
          0.0, 10000.0, service=A),
    Param("osl.frozen_ms", 10.0, "ms", "a joint encoder unchanged this long while its motor moves is frozen (hold)",
          2.0, 200.0, service=A),
    Param("osl.frozen_motion_deg", 0.3, "deg", "how far the motor must move meanwhile for a frozen encoder", 0.01, 10.0, service=A),
    Param("osl.imu_fault_ms", 10.0, "ms", "non-finite IMU samples this long: hold (shorter: the last good sample, flagged)",
          1.0, 200.0, service=A),
    Param("osl.homing_s", 1.0, "s", "homing at start: ramp from the measured pose to the stance pose at the safe "
          "impedance", 0.1, 10.0, service=A),
    Param("osl.estop", False, "", "emergency stop: both joints to the safe impedance, latched; false again resets "
          "(dashboard: clinician role, audited)", tunable=True, service=A),
]
