"""The fixed-size arrays the compiled EKF works on (:mod:`services.estimation.kernel_step`), by index.

One place for the layout, read by the kernels (numba folds module-level integers into constants) and by
their Python wrapper :class:`services.estimation.compiled.CompiledLegEKF`, which fills and reads them.
"""
N = 10

# ---- float state ``sf``
X0 = 0               # x (10): q (w, x, y, z), p, v
SIG0 = 10            # Σ (10 × 10), row-major
T_LAST = 110         # t of the last step
ONSET_T = 111        # stance_onset_t
END_T = 112          # stance_end_t
KNEE = 113           # last valid encoder values, rad
ANKLE = 114
TILT_G = 115         # GravityTracker.g (3)
TILT_AGE = 118
WHY_VAL = 119        # the number in the divergence reason (position std, m; or the gated count)
MAX_VIOL = 120       # ProjectionStats.max_violation
SF = 121

# ---- integer state ``si``
INIT = 0
DIVERGED = 1
STANCE = 2
ANCHORED = 3
CONSEC0 = 4          # consecutive gated innovations: accel, lidar, toe
TILT_HAS_G = 7
TILT_STARTED = 8
WHY = 9              # divergence reason code (WHY_TEXT)
WHY_K = 10           # which sensor, for WHY_GATED
PS0 = 11             # ProjectionStats: calls, iterations, qp_calls, qp_failures, active_set_solves,
PS_FIELDS = ("calls", "iterations", "qp_calls", "qp_failures", "active_set_solves", "unconverged", "skipped")
SI = PS0 + len(PS_FIELDS)
PS_CALLS, PS_ITER, PS_QP, PS_QPFAIL, PS_ACTIVE, PS_UNCONV, PS_SKIP = range(PS0, SI)

WHY_NONE, WHY_S_NOT_PD, WHY_PROJ_SINGULAR, WHY_NONFINITE, WHY_POS_STD, WHY_GATED = range(6)
CONSEC_NAMES = ("accel", "lidar", "toe")

# ---- counters ``cnt``: LegEKF.COUNTERS, in its order
(C_STEPS, C_IMU_REJ, C_IMU_SAT, C_JOINTS_REJ, C_LIDAR_INVALID, C_LIDAR_REJ, C_LIDAR_GATED, C_LIDAR_USED,
 C_ACCEL_GATED, C_ACCEL_SKIPPED, C_TOE_GATED, C_TOE_USED, C_ANCHORS, C_DIVERGENCES, C_REINITS, C_PQP_CALLS,
 C_PQP_FAIL, C_PUNCONV, C_PACTIVE, C_PSKIP) = range(20)
NC = 20

# ---- parameters ``pa`` (EKFParams, plus the derived correlation factor and the projector's settings)
(P_SG, P_SA, P_SL, P_SF, P_DYN, P_GYRO_GAIN, P_CORR, P_USE_LIDAR, P_LMIN, P_LMAX, P_GRANGE, P_ARANGE, P_TOE_DELAY,
 P_MIN_SWING, P_IMPACT, P_GATE_A, P_GATE_L, P_GATE_T, P_MAX_POS, P_MAX_CONSEC, P_INIT_TILT, P_INIT_POS, P_INIT_VEL,
 P_DT, P_G, P_TOL, P_MAX_ITER, P_TAU) = range(28)
NP = 28

# ---- leg model constants ``md`` (LegModel's scalar fast path)
M_RTI = 0            # R_TI (9)
M_RTIT = 9           # R_TIᵀ (9)
M_RI = 18            # r_I (3)
M_HIP = 21           # hip in IMU coordinates (3)
M_LID = 24           # Lid0 in IMU coordinates (3)
M_BEAM = 27          # the LIDAR beam in IMU coordinates (3)
M_TX = 30            # the thigh x axis in IMU coordinates (3)
M_FEMUR = 33         # hip → knee in IMU coordinates (3)
M_LT, M_LS, M_AH, M_TOE, M_HEEL, M_RTI_IDENTITY = 36, 37, 38, 39, 40, 41
NM = 42

# ---- one frame in ``inp`` (n, NI)
(I_T, I_G0, I_G1, I_G2, I_A0, I_A1, I_A2, I_KNEE, I_ANKLE, I_LIDAR, I_HAS_LIDAR, I_LIDAR_VALID, I_STANCE,
 I_SAT) = range(14)
NI = 14

# ---- one estimate in ``out`` (n, NO): x, Σ's diagonal, the points, and the flags
O_X = 0
O_COV = 10
O_PTS = 20           # knee, ankle, heel, toe, hip, lidar, imu (3 each)
POINTS = ("knee", "ankle", "heel", "toe", "hip", "lidar", "imu")
O_THIGH = 41
O_HIP_H = 42
O_STANCE = 43
O_TOE_ACTIVE = 44
O_LIDAR_USED = 45
O_KNEE = 46
O_ANKLE = 47
O_DIVERGED = 48    # the filter's diverged flag after the step (the service's degraded episodes)
NO = 49
