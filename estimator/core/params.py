"""Named slots of the flat parameter array ``prm`` (filter dtype) and int64 state ``iv``.

The slot numbers are generated from the name tuples below, never written by hand. Kernels use
the module-level constants (numba freezes them at compile time).
"""

import numpy as np

PARAM_NAMES = (
    # process noise (continuous spectral densities; discretised as Q_d = Q_c·dt)
    "gyro_noise",        # rad/s/√Hz
    "accel_noise",       # m/s²/√Hz
    "gyro_bias_rw",      # rad/s²/√Hz
    "accel_bias_rw",     # m/s³/√Hz
    "mag_bias_rw",       # gauss/s/√Hz
    "baro_bias_rw",      # m/s/√Hz
    "gnss_bias_sigma",   # m, stationary σ of the Gauss-Markov GNSS position error (horizontal)
    "gnss_bias_sigma_d",  # m, same, vertical
    "gnss_bias_tau",     # s, its correlation time
    # χ² gates in σ
    "gate_gnss_pos",
    "gate_gnss_vel",
    "gate_baro",
    "gate_mag",
    # geometry and world model
    "lever_x", "lever_y", "lever_z",          # GNSS antenna in body FRD, m
    "mag_n_x", "mag_n_y", "mag_n_z",          # Earth field in NED, gauss
    "gravity",                                # m/s², along +down
    # manoeuvre uncertainty while bridging an IMU gap (dropout or time jump)
    "gap_accel_sigma",   # m/s²
    "gap_rate_sigma",    # rad/s
    # IMU sanity limits: samples outside are rejected and counted
    "gyro_limit",        # rad/s
    "accel_limit",       # m/s²
    # runtime slot written by the kernel: the newest raw gyro sample ω_m (rad/s), for the
    # lever-arm term of the GNSS velocity model
    "gyro_meas_x", "gyro_meas_y", "gyro_meas_z",
    # 1: add the second-order mean terms to the propagation (eskf/second_order.py); 0: first order
    "second_order",
    # iterated update (eskf/iterated_update.py, ``--filter iekf``): 1 = iterate the nonlinear measurements
    "iterated",
    "iekf_max_iter",     # steps per fusion, the final Gauss-Newton step included (1 = single-step ESKF)
    "iekf_tol",          # convergence: max |δ| of a step (tangent units: rad, m, m/s, gauss ...)
    "iekf_mode",         # 0 Gauss-Newton, 1 Levenberg-Marquardt (Nielsen), 2 Armijo line search
    "iekf_lm_tau",       # LM: initial damping λ₀ (relative to the prior information)
)
PRM = {name: i for i, name in enumerate(PARAM_NAMES)}
N_PARAMS = len(PARAM_NAMES)
PRM_GYRO_NOISE = PRM["gyro_noise"]
PRM_ACCEL_NOISE = PRM["accel_noise"]
PRM_GYRO_BIAS_RW = PRM["gyro_bias_rw"]
PRM_ACCEL_BIAS_RW = PRM["accel_bias_rw"]
PRM_MAG_BIAS_RW = PRM["mag_bias_rw"]
PRM_BARO_BIAS_RW = PRM["baro_bias_rw"]
PRM_GNSS_BIAS_SIGMA = PRM["gnss_bias_sigma"]
PRM_GNSS_BIAS_SIGMA_D = PRM["gnss_bias_sigma_d"]
PRM_GNSS_BIAS_TAU = PRM["gnss_bias_tau"]
PRM_SECOND_ORDER = PRM["second_order"]
PRM_ITERATED = PRM["iterated"]
PRM_IEKF_MAX_ITER = PRM["iekf_max_iter"]
PRM_IEKF_TOL = PRM["iekf_tol"]
PRM_IEKF_MODE = PRM["iekf_mode"]
PRM_IEKF_LM_TAU = PRM["iekf_lm_tau"]
PRM_GATE0 = PRM["gate_gnss_pos"]   # gates in MEAS order (gnss_pos, gnss_vel, baro, mag)
PRM_LEVER_X = PRM["lever_x"]
PRM_MAG_N = PRM["mag_n_x"]
PRM_GRAVITY = PRM["gravity"]
PRM_GYRO_LIMIT = PRM["gyro_limit"]
PRM_GAP_ACCEL = PRM["gap_accel_sigma"]
PRM_GAP_RATE = PRM["gap_rate_sigma"]
PRM_ACCEL_LIMIT = PRM["accel_limit"]
PRM_GYRO_MEAS_X = PRM["gyro_meas_x"]

INT_NAMES = (
    "initialised",
    "t_last_imu_us",     # sample time of the newest IMU sample accepted into the buffer
    "t_horizon_us",      # time of the delayed-horizon state x
    "delay_us",          # fusion-horizon delay behind the newest IMU sample
    "cov_decim",         # covariance prediction every N IMU samples
    "cov_n",             # IMU samples accumulated since the last covariance prediction
    "imu_head",          # ring index of the next write
    "imu_count",         # samples in the ring (horizon → newest)
    "n_imu",             # IMU samples accepted
    "n_bad_dt",          # IMU samples with dt ≤ 0 or > max_dt: not integrated
    "n_bad_imu",         # IMU samples with NaN/Inf/out-of-range values: dropped
    "n_imu_overflow",    # ring overflowed: oldest sample dropped before the horizon used it
    "n_meas_late",       # measurements older than the horizon on arrival
    "n_meas_full",       # measurement queue full
    "n_meas_bad",        # measurements of unknown kind / bad dimension
    "max_dt_us",
    "n_cov_predict",
    "meas_queue_min_us",  # earliest sample time in the measurement queue (int64 max if empty)
    # aiding control (eskf/aid_control.py, EKF2's control_status): timeouts (0 = off), the last time
    # each aid source fused or was reset (horizon sample times), the magnetometer's fusion mode,
    # and the resets and fallbacks counted
    "gnss_reset_timeout_us",  # sustained GNSS rejection before position / velocity reset to the fix
    "mag_fault_timeout_us",   # sustained magnetometer rejection before the next fallback mode
    "t_pos_aid_us",      # horizontal position fused or reset (EKF2 _time_last_hor_pos_fuse)
    "t_vel_aid_us",      # velocity fused or reset
    "t_mag_aid_us",      # magnetometer fused in its current mode, or mode changed
    "mag_mode",          # 0: 3-D field, 1: magnetic heading only, 2: not fused (mag fault)
    "t_aid_reset_us",    # sample time of the newest reset or fallback
    "n_pos_reset",       # horizontal position reset to a GNSS fix
    "n_vel_reset",       # velocity reset to a GNSS fix
    "n_mag_heading",     # 3-D magnetometer fusion fell back to heading only
    "n_mag_off",         # heading fusion fell back to none (mag fault)
    "n_mag_3d",          # returned to 3-D fusion after a fallback (its innovation passed the gate)
    "hz_phase",          # the horizon engine's cursor between events (core/horizon.py: PH_*)
)
IV = {name: i for i, name in enumerate(INT_NAMES)}
N_INTS = len(INT_NAMES)
IV_INIT = IV["initialised"]
IV_T_LAST = IV["t_last_imu_us"]
IV_T_HOR = IV["t_horizon_us"]
IV_DELAY = IV["delay_us"]
IV_DECIM = IV["cov_decim"]
IV_COV_N = IV["cov_n"]
IV_HEAD = IV["imu_head"]
IV_COUNT = IV["imu_count"]
IV_N_IMU = IV["n_imu"]
IV_BAD_DT = IV["n_bad_dt"]
IV_BAD_IMU = IV["n_bad_imu"]
IV_IMU_OVF = IV["n_imu_overflow"]
IV_MEAS_LATE = IV["n_meas_late"]
IV_MEAS_FULL = IV["n_meas_full"]
IV_MEAS_BAD = IV["n_meas_bad"]
IV_MAX_DT = IV["max_dt_us"]
IV_N_COVP = IV["n_cov_predict"]
IV_MQ_MIN = IV["meas_queue_min_us"]
IV_GNSS_RESET_TO = IV["gnss_reset_timeout_us"]
IV_MAG_FAULT_TO = IV["mag_fault_timeout_us"]
IV_T_POS_AID = IV["t_pos_aid_us"]
IV_T_VEL_AID = IV["t_vel_aid_us"]
IV_T_MAG_AID = IV["t_mag_aid_us"]
IV_MAG_MODE = IV["mag_mode"]
IV_T_AID_RESET = IV["t_aid_reset_us"]
IV_N_POS_RESET = IV["n_pos_reset"]
IV_N_VEL_RESET = IV["n_vel_reset"]
IV_N_MAG_HDG = IV["n_mag_heading"]
IV_N_MAG_OFF = IV["n_mag_off"]
IV_N_MAG_3D = IV["n_mag_3d"]
IV_HZ_PHASE = IV["hz_phase"]


def new_params(dtype) -> np.ndarray:
    return np.zeros(N_PARAMS, dtype=dtype)


def new_ints() -> np.ndarray:
    iv = np.zeros(N_INTS, dtype=np.int64)
    iv[IV_MQ_MIN] = np.iinfo(np.int64).max
    return iv


# ---------------------------------------------------------------------------------------------
# MEKF (attitude + gyro bias). Its ``prm`` and ``iv`` arrays are the ESKF tables above followed by
# MEKF-only slots, so every shared slot (mag_n, gravity, gyro limits, gyro_meas, gate_mag, the
# IMU counters ...) has the same index in both filters and the shared measurement models read
# either. Names already present above are not repeated.
# ---------------------------------------------------------------------------------------------
_MEKF_PARAM_EXTRA = (
    "gate_heading",      # χ² gate in σ, magnetic heading
    "gate_gravity",      # χ² gate in σ, accelerometer tilt
    "accel_sigma",       # m/s², 1-σ per axis of the window-mean specific force used as gravity reference
    "accel_norm_gate",   # m/s², reject tilt updates with |‖f‖ − ‖ĥ‖| above this (≤ 0: off)
    "kin_a_ned_x", "kin_a_ned_y", "kin_a_ned_z",   # caller's kinematic acceleration estimate, NED, m/s²
    "kin_v_b_x", "kin_v_b_y", "kin_v_b_z",         # caller's body-frame velocity (e.g. airspeed), m/s
    # effective inputs of the gravity model (written by the kernel before each tilt update):
    # h = R(q)ᵀ(a_n − g_n) + (ω_m − b_g) × v_b ; zero when no (fresh) kinematic input is set
    "grav_a_n_x", "grav_a_n_y", "grav_a_n_z",
    "grav_v_b_x", "grav_v_b_y", "grav_v_b_z",
)
MEKF_PARAM_NAMES = PARAM_NAMES + tuple(n for n in _MEKF_PARAM_EXTRA if n not in PRM)
MPRM = {name: i for i, name in enumerate(MEKF_PARAM_NAMES)}
N_MEKF_PARAMS = len(MEKF_PARAM_NAMES)
MPRM_GATE_MAG = MPRM["gate_mag"]
MPRM_GATE_HEADING = MPRM["gate_heading"]
MPRM_GATE_GRAVITY = MPRM["gate_gravity"]
MPRM_ACCEL_SIGMA = MPRM["accel_sigma"]
MPRM_ACCEL_NORM_GATE = MPRM["accel_norm_gate"]
MPRM_KIN_A_NED = MPRM["kin_a_ned_x"]
MPRM_KIN_V_B = MPRM["kin_v_b_x"]
MPRM_GRAV_A_N = MPRM["grav_a_n_x"]
MPRM_GRAV_V_B = MPRM["grav_v_b_x"]

_MEKF_INT_EXTRA = (
    "grav_every",        # fuse the accelerometer as gravity every N accepted IMU samples (0: never)
    "grav_n",            # samples in the current accelerometer window
    "kin_mode",          # 0: none, 1: kinematic a_ned supplied, 2: body velocity supplied (ω × v_b)
    "t_kin_us",          # time the kinematic input refers to
    "kin_timeout_us",    # kinematic input older than this is ignored (tilt falls back to the norm gate)
    "mq_count",          # measurements waiting in the queue
    "pre_n",             # IMU samples averaged before initialisation
    "n_grav_norm_gated",  # tilt updates refused by the specific-force norm gate
    "n_kin_stale",       # tilt updates made without the kinematic input because it was stale
    "n_hist_reset",      # attitude history cleared by a time jump
    "t_v0_us",           # start of the current velocity-difference interval (the fix it began at)
)
MEKF_INT_NAMES = INT_NAMES + tuple(n for n in _MEKF_INT_EXTRA if n not in IV)
MIV = {name: i for i, name in enumerate(MEKF_INT_NAMES)}
N_MEKF_INTS = len(MEKF_INT_NAMES)
MIV_GRAV_EVERY = MIV["grav_every"]
MIV_GRAV_N = MIV["grav_n"]
MIV_KIN_MODE = MIV["kin_mode"]
MIV_T_KIN = MIV["t_kin_us"]
MIV_KIN_TIMEOUT = MIV["kin_timeout_us"]
MIV_MQ_COUNT = MIV["mq_count"]
MIV_PRE_N = MIV["pre_n"]
MIV_N_NORM_GATED = MIV["n_grav_norm_gated"]
MIV_N_KIN_STALE = MIV["n_kin_stale"]
MIV_N_HIST_RESET = MIV["n_hist_reset"]
MIV_T_V0 = MIV["t_v0_us"]


def new_mekf_params(dtype) -> np.ndarray:
    return np.zeros(N_MEKF_PARAMS, dtype=dtype)


def new_mekf_ints() -> np.ndarray:
    return np.zeros(N_MEKF_INTS, dtype=np.int64)
