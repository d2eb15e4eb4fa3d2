"""MEKF kernels: right (body-frame) attitude error, q = q̂ ⊗ Exp(δθ); attitude + gyro bias, 6 states.

Nominal state (layout ``mekf``, see layout.py): q_nb [w,x,y,z], b_gyr_rps. Error state: δθ, δb_g.
The gyro measures ω_m = ω + b_g + n_g; the bias is a random walk, ḃ_g = n_bg. Optionally (the
``mekf_ba`` layout, 9 states) the accelerometer bias b_acc_mps2 too, a random walk ḃ_a = n_ba
with F = I, Q_d = σ_ba²Δt I; it enters only the tilt model (models/gravity.py: + b_a). Every
kernel reads the offsets from ``lay``; the accelerometer-bias terms are skipped when it is absent.

Continuous error dynamics (ω = ω_m − b̂_g), checked numerically in tests/test_mekf.py:
    δθ̇ = −[ω]× δθ − δb_g − n_g,      δḃ_g = n_bg
    A = [[−[ω]×, −I], [0, 0]],       G = [[−I, 0], [0, I]]  (noise order n_g, n_bg)
Discrete over one IMU interval Δt (ω constant over the interval):
    F = [[Φ, −I Δt], [0, I]],  Φ = Exp(−ω Δt) = R(ω Δt)ᵀ
    P ← F P Fᵀ + Q_d,   Q_d = diag(σ_g² I, σ_bg² I)·Δt
written out by blocks (E = Φ P_θθ − Δt P_bθ, C = Φ P_θb − Δt P_bb):
    P_θθ ← E Φᵀ − Δt C + σ_g²Δt I,   P_θb ← C,   P_bb ← P_bb + σ_bg²Δt I
about 150 flops, upper triangle computed and mirrored.
After injecting δx: q ← q̂ ⊗ Exp(δθ), b ← b̂ + δb, then the reset Jacobian P ← G P Gᵀ with
G_θθ = I − [½δθ]× (CONVENTIONS.md).

Measurements (one shared update, update.kalman_update; models in models/):
* velocity-difference tilt (``mekf_velocity_fix``, the tilt reference of a moving vehicle with
  GNSS): between two velocity fixes the specific force integrates to the velocity change,
  ∫ R f dt = v₂ − v₁ − g_n Δt. The MEKF integrates the specific force in the dead-reckoned
  (gyro-only) frame at every IMU sample and keeps the running sums in the attitude history, so
  the mean specific force over [t₁, t₂], referred to the body frame at t₂ by the gyro, is the
  gravity model's measurement with a_n = (v₂ − v₁)/Δt, fused against the attitude at t₂ (delayed
  fusion, below). No steady-turn assumption, no latency error, no gyro-bias lever arm. Why not the
  ω × v_b compensation below for GNSS: v_b = R̂ᵀ v_ned from a 120 ms-old fix rotated with the
  current attitude, and the gyro-bias column [v_b]× (a 50 m/s lever) turns a 20 mg accelerometer
  bias into a 0.2 °/s gyro-bias error, i.e. degrees of pitch even in level flight, while the heading
  error enters v_b unmodelled (in the SITL cruise: roll/pitch RMSE 5°/9°). While fixes keep
  coming, the plain window updates (next item) are not made.
* gravity (accelerometer tilt, models/gravity.py): the IMU's own specific force, averaged over
  ``grav_every`` samples. The window sum is kept in the *current* body frame, Σ ← Φ Σ + f_k,
  so the mean refers to the end of the window and rotation during the window biases nothing.
  The kinematic acceleration is subtracted when the caller supplies it (``kin_mode`` 1: NED
  acceleration, e.g. GNSS velocity differences; 2: body velocity v_b, a_b ≈ ω × v_b), if it is no
  older than ``kin_timeout_us``. Independently, the update is refused when
  |‖f_m‖ − ‖h(x̂)‖| > ``accel_norm_gate`` (PX4 attitude_estimator_q fuses the accelerometer only
  with ‖f‖ within 10% of g unless it compensates): a coordinated turn (‖f‖ = g/cos φ) or any
  uncompensated manoeuvre then leaves the attitude to the gyro instead of dragging it toward
  wings-level. Refusals set FUSE_REJECT_ACCEL_NORM in the status record and are counted. The
  gate alone is a weak guard (measured in tests/test_mekf.py): a 30° turn is refused only once
  ‖f‖ > 1.1 g, i.e. beyond 24.6° of bank, so the roll-in is fused uncompensated and leaves the
  same ~6° error (and a corrupted gyro bias) as no gate at all; gentler turns are never refused.
  With either kinematic input it stays within 0.5° (a_ned held at 10 Hz: 0.43°, v_b: 0.30°).
* mag (3-D, models/mag.py, no hard-iron block in this layout) and heading (1-D, models/heading.py):
  either a heading value from an independent source, or -- the magnetic heading -- the raw body
  field, levelled inside the model with the estimate (``mag_heading_model``), so the tilt the
  levelling uses is part of h and its Jacobian rather than an unmodelled feedback. With an
  uncalibrated hard iron, fuse the magnetic heading, not the 3-D field (a 3-D update reads the
  hard iron as tilt through the vertical field), and with a variance that reflects its bias-like
  error (firmware_sim/estimator_task.py: the white-noise equivalent of a Gauss-Markov error).

Delayed fusion, and why not the ESKF's fusion horizon: every measurement carries its sample
time t_us. The MEKF keeps a ring of the gyro-only (dead-reckoned) attitude q_dr at every IMU
sample; a measurement sampled at t_s < t is fused against the attitude the filter had at t_s,
    q̂_s = q̂ ⊗ ΔQ⁻¹,  ΔQ = q_dr(t_s)⁻¹ ⊗ q_dr(t)    (the gyro rotation from t_s to t),
with its Jacobian mapped to today's error: q_s = q̂_s ⊗ Exp(R(ΔQ)(δθ + Δt δb_g)) to first order,
so H_θ = H_θ,s R(ΔQ) and H_b = H_b,s + Δt H_θ,s R(ΔQ). The correction is injected at the current
time, so there is no output predictor to re-run: the cost is a binary search and one quaternion
product per measurement, not a replay of the buffered IMU samples. What it neglects is the gyro
noise accumulated over the delay in the cross-covariance (σ_g²·Δt, ~4e-10 rad² for 150 ms with
the default gyro), far below the attitude variance. For the ESKF this shortcut is wrong (a late
GNSS fix is correlated with velocity and position through the whole interval); for an
attitude-only filter the relative rotation is known from the gyro. Measurements older than the
ring (``history`` IMU samples) or from before a time jump are rejected as late and counted;
measurements stamped in the future wait in the queue until the filter reaches their time.

IMU sanity: NaN/Inf/out-of-range samples are rejected and counted with the state unchanged;
dt ≤ 0 samples are dropped; dt > max_dt is a time jump: nothing is integrated, P grows for the
elapsed time (ω = 0), the attitude history is cleared and the filter time moves on.

All kernels are @njit(cache=True), allocation-free, dtype-generic (float32/float64 from the same
source: every constant is built from the array dtype), no fastmath.
"""

import numpy as np
from numba import njit

from estimator.core.attempts import AH_LEN, ATTEMPT_RING_LEN, attempt_capture, attempt_view, attempt_words
from estimator.core.kernel_common import (
    attitude_reset,
    fmat_nonrt,
    fvec_nonrt,
    imu_sample_ok,
    ivec_nonrt,
    queue_oldest_due,
    queue_put,
    ring_tail,
    status_view,
    status_words,
)
from estimator.core.layout import BLK_ATT, BLK_BA, BLK_BG, MEKF_PACK
from estimator.core.params import (
    IV_BAD_DT,
    IV_BAD_IMU,
    IV_COUNT,
    IV_HEAD,
    IV_INIT,
    IV_MAX_DT,
    IV_MEAS_BAD,
    IV_MEAS_FULL,
    IV_MEAS_LATE,
    IV_N_IMU,
    IV_T_LAST,
    MIV_GRAV_EVERY,
    MIV_GRAV_N,
    MIV_KIN_MODE,
    MIV_KIN_TIMEOUT,
    MIV_MQ_COUNT,
    MIV_N_HIST_RESET,
    MIV_N_KIN_STALE,
    MIV_N_NORM_GATED,
    MIV_PRE_N,
    MIV_T_KIN,
    MIV_T_V0,
    MPRM_ACCEL_NORM_GATE,
    MPRM_ACCEL_SIGMA,
    MPRM_GATE_GRAVITY,
    MPRM_GATE_HEADING,
    MPRM_GATE_MAG,
    MPRM_GRAV_A_N,
    MPRM_GRAV_V_B,
    MPRM_KIN_A_NED,
    MPRM_KIN_V_B,
    PRM_ACCEL_BIAS_RW,
    PRM_GYRO_BIAS_RW,
    PRM_GYRO_MEAS_X,
    PRM_GYRO_NOISE,
)
from estimator.core.so3 import quat_exp, quat_exp_s, quat_mul, quat_mul_s, quat_normalise, quat_rot_s, quat_to_rot
from estimator.core.status import (
    FUSE_REJECT_ACCEL_NORM,
    MAX_MEAS_DIM,
    MEAS_GRAVITY,
    MEAS_HEADING,
    MEAS_MAG,
)
from estimator.core.update import kalman_update
from estimator.models.gravity import gravity_model
from estimator.models.heading import heading_model, mag_heading_model
from estimator.models.mag import mag_model

MAX_HCOLS = 12
# float accumulator array ``acc``
ACC_F = 0         # window Σ specific force, kept in the current body frame (3)
ACC_W = 3         # window Σ raw gyro (3)
ACC_QDR = 6       # dead-reckoned attitude q_dr (4), the clock of the attitude history
ACC_PF = 10       # pre-initialisation Σ specific force (3)
ACC_PW = 13       # pre-initialisation Σ raw gyro (3)
# velocity-difference tilt (mekf_velocity_fix): sums since the epoch t₀ = iv[MIV_T_V0], the start of
# the current interval, over IMU samples j with t₀ < t_j ≤ t (g_j = R(q_dr,j) f_j Δt_j, q_dr frame):
ACC_DV = 16       # A = Σ g_j, the specific force integrated in the dead-reckoned frame, m/s (3)
ACC_DB = 19       # B = Σ (t_j − t₀) g_j, its first moment in time, m (3)
ACC_V0 = 22       # the velocity fix at t₀, v_ned (3), m/s
ACC_V0_VAR = 25   # its variance per axis, (m/s)²
ACC_MWIN = 26     # lever of the gyro-bias term of the window being fused, m/s² per rad/s (3)
ACC_LEN = 29

# kin_mode values
KIN_NONE = 0
KIN_A_NED = 1
KIN_V_BODY = 2
KIN_VEL_NED = 3   # velocity fixes (e.g. GNSS): tilt from velocity differences; an interval is open
KIN_VEL_ARMED = 4  # velocity fixes: the ΔV sums run (since iv[MIV_T_V0]), no interval open yet


RET_REJECTED = -1
RET_STARTED = -2      # mekf_velocity_fix: the fix started a velocity-difference interval, nothing fused
RET_WAIT = -3         # mekf_velocity_fix: the fix is inside the current interval (shorter than the window)
# queue tag of a magnetic heading given as the raw body field (3 values); its status row is "heading"
KIND_MAG_HEADING = 64 + MEAS_HEADING
# mekf_fuse tag of a velocity-difference tilt window (status row "gravity"): the gravity model plus
# the window's gyro-bias term [m]× δb_g (m = acc[ACC_MWIN], see mekf_velocity_fix)
KIND_GRAV_WINDOW = 64 + MEAS_GRAVITY


NC = MAX_MEAS_DIM   # columns of the 2-D float buffer with the 6-state layout (see n_cols)


def n_cols(n: int) -> int:
    """Columns of the packed float matrices (P, history, queue rows, work rows): n wide for P and at
    least MAX_MEAS_DIM (measurement rows). NC for the 6-state layout, 9 with the accelerometer bias."""
    return max(n, MAX_MEAS_DIM)


def work_len(n: int, nx: int) -> int:
    """Length of the 1-D float work buffer ``wk`` (u, y, dx, q1, q2, xs, zt, rr)."""
    return 6 + 6 + n + 4 + 4 + nx + 6 + 6


def work_rows(n: int) -> int:
    """Rows of the 2-D float work buffer ``wm`` (S, G, HP, Kt, Bt, Hc, Hd, R, D, E, C)."""
    return 6 * 2 + 6 * 3 + 6 + 6 + 3 * 4


@njit(cache=True)
def _views(wk, wm, n, nx):
    """Named scratch arrays as views of the work buffers: 1-D slices of ``wk`` and row blocks of
    ``wm`` (NC columns). Row slicing is cheap; ``reshape`` costs ~80 ns per view in numba.
    Matrices narrower than NC (R, D, E, C: 3×3) use their first columns. S, G (6×6) and HP, Kt,
    Bt (6×n) are the shared update's work arrays."""
    o6 = 12 + n
    o7 = o6 + 4
    o8 = o7 + 4
    o9 = o8 + nx
    u = wk[0:6]
    y = wk[6:12]
    dx = wk[12:o6]
    q1 = wk[o6:o7]
    q2 = wk[o7:o8]
    xs = wk[o8:o9]
    zt = wk[o9:o9 + 6]
    rr = wk[o9 + 6:o9 + 12]
    S = wm[0:6]
    G = wm[6:12]
    HP = wm[12:18]
    Kt = wm[18:24]
    Bt = wm[24:30]
    Hc = wm[30:36]
    Hd = wm[36:42]
    R = wm[42:45]
    D = wm[45:48]
    E = wm[48:51]
    C = wm[51:54]
    return S, G, HP, Kt, Bt, u, y, Hc, dx, R, D, E, C, q1, q2, xs, zt, rr, Hd


# --------------------------------------------------------------------------------------------
# error dynamics (continuous, for the Jacobian tests and as the reference of the discrete F)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def mekf_error_dynamics(x, lay, g0, g1, g2, A, G):
    """Continuous-time δẋ = A δx + G n at nominal x and raw gyro ω_m (n = [n_g, n_bg]).

    A = [[−[ω]×, −I], [0, 0]],  G = [[−I, 0], [0, I]],  ω = ω_m − b̂_g.
    """
    ig = lay[2 * BLK_BG]
    ea, eg = lay[2 * BLK_ATT + 1], lay[2 * BLK_BG + 1]
    zero = A.dtype.type(0.0)
    one = A.dtype.type(1.0)
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            A[i, j] = zero
            G[i, j] = zero
    w0, w1, w2 = g0 - x[ig], g1 - x[ig + 1], g2 - x[ig + 2]
    # −[ω]×
    A[ea, ea + 1] = w2
    A[ea, ea + 2] = -w1
    A[ea + 1, ea] = -w2
    A[ea + 1, ea + 2] = w0
    A[ea + 2, ea] = w1
    A[ea + 2, ea + 1] = -w0
    for k in range(3):
        A[ea + k, eg + k] = -one
        G[ea + k, k] = -one
        G[eg + k, 3 + k] = one
    eba = lay[2 * BLK_BA + 1]
    if eba >= 0:                        # optional accelerometer bias: a random walk, δḃ_a = n_ba
        for k in range(3):
            G[eba + k, 6 + k] = one


# --------------------------------------------------------------------------------------------
# covariance propagation, written out by blocks
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def mekf_cov_predict(P, lay, D, E, C, dt, qg, qb, qa):
    """P ← F P Fᵀ + Q_d with F = [[Φ, −Δt I], [0, I]], Φ = Dᵀ (D = R(ω Δt)); Q_d diag (qg, qb).

    With the optional accelerometer-bias block (F = I there, Q_d = qa I): P_θa ← Φ P_θa − Δt P_ba,
    P_aa ← P_aa + qa I; P_ba (gyro bias × accelerometer bias) is unchanged."""
    ea, eg = lay[2 * BLK_ATT + 1], lay[2 * BLK_BG + 1]
    eba = lay[2 * BLK_BA + 1]
    if eba >= 0:        # before P_θθ, P_θb change: uses the old P_θa and P_ba
        for j in range(3):
            p0, p1, p2 = P[ea, eba + j], P[ea + 1, eba + j], P[ea + 2, eba + j]
            for i in range(3):
                s = D[0, i] * p0 + D[1, i] * p1 + D[2, i] * p2 - dt * P[eg + i, eba + j]
                E[i, j] = s
            for i in range(3):
                P[ea + i, eba + j] = E[i, j]
                P[eba + j, ea + i] = E[i, j]
            P[eba + j, eba + j] += qa
    # E = Φ P_θθ − Δt P_bθ ;  C = Φ P_θb − Δt P_bb   (Φ[i,k] = D[k,i])
    for i in range(3):
        d0, d1, d2 = D[0, i], D[1, i], D[2, i]
        for j in range(3):
            E[i, j] = d0 * P[ea, ea + j] + d1 * P[ea + 1, ea + j] + d2 * P[ea + 2, ea + j] - dt * P[eg + i, ea + j]
            C[i, j] = d0 * P[ea, eg + j] + d1 * P[ea + 1, eg + j] + d2 * P[ea + 2, eg + j] - dt * P[eg + i, eg + j]
    # P_θθ = E Φᵀ − Δt C + qg I   (Φᵀ = D), upper triangle then mirrored
    for i in range(3):
        for j in range(i, 3):
            s = E[i, 0] * D[0, j] + E[i, 1] * D[1, j] + E[i, 2] * D[2, j] - dt * C[i, j]
            if i == j:
                s += qg
            P[ea + i, ea + j] = s
            P[ea + j, ea + i] = s
    for i in range(3):
        for j in range(3):
            P[ea + i, eg + j] = C[i, j]
            P[eg + j, ea + i] = C[i, j]
        P[eg + i, eg + i] += qb


@njit(cache=True)
def _cov_ceiling(P, var_max):
    """Scale row and column i by √(max/Pᵢᵢ) where Pᵢᵢ > max: a congruence, so P stays PSD."""
    n = P.shape[0]
    for i in range(n):
        if P[i, i] > var_max[i]:
            s = np.sqrt(var_max[i] / P[i, i])
            for j in range(n):
                P[i, j] *= s
                P[j, i] *= s


# --------------------------------------------------------------------------------------------
# error injection and reset
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def mekf_inject(x, dx, P, lay, q1, q2):
    """x ← x ⊞ dx (q ← q̂ ⊗ Exp(δθ), b ← b̂ + δb), then P ← G P Gᵀ with G_θθ = I − [½δθ]×."""
    ia, ig = lay[2 * BLK_ATT], lay[2 * BLK_BG]
    ea, eg = lay[2 * BLK_ATT + 1], lay[2 * BLK_BG + 1]
    quat_exp(dx[ea], dx[ea + 1], dx[ea + 2], q1)
    quat_mul(x[ia:ia + 4], q1, q2)
    quat_normalise(q2)
    for k in range(4):
        x[ia + k] = q2[k]
    for k in range(3):
        x[ig + k] += dx[eg + k]
    iba, eba = lay[2 * BLK_BA], lay[2 * BLK_BA + 1]
    if iba >= 0:
        for k in range(3):
            x[iba + k] += dx[eba + k]
    attitude_reset(P, ea, dx[ea], dx[ea + 1], dx[ea + 2])


# --------------------------------------------------------------------------------------------
# attitude history (ring of dead-reckoned attitudes at the IMU sample times)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _hist_push(iv, hist_t, hist_q, hist_a, t_us, acc):
    nh = hist_t.shape[0]
    h = iv[IV_HEAD]
    hist_t[h] = t_us
    for k in range(4):
        hist_q[h, k] = acc[ACC_QDR + k]
    for k in range(6):
        hist_a[h, k] = acc[ACC_DV + k]      # A, then B (ACC_DB = ACC_DV + 3)
    iv[IV_HEAD] = (h + 1) % nh
    if iv[IV_COUNT] < nh:
        iv[IV_COUNT] += 1


@njit(cache=True)
def _dv_rebase(iv, acc, hist_a, slot, t_e):
    """Move the epoch of the ΔV sums (A, B; ring and running) to the sample at ring ``slot``, time t_e:
    A' = A − A_e,  B' = B − B_e − (t_e − t₀)(A − A_e). Exact for every row (the sums are linear)."""
    T = acc.dtype.type
    s = T(t_e - iv[MIV_T_V0]) * T(1e-6)
    a0, a1, a2 = hist_a[slot, 0], hist_a[slot, 1], hist_a[slot, 2]
    b0, b1, b2 = hist_a[slot, 3], hist_a[slot, 4], hist_a[slot, 5]
    for h in range(hist_a.shape[0]):
        da0, da1, da2 = hist_a[h, 0] - a0, hist_a[h, 1] - a1, hist_a[h, 2] - a2
        hist_a[h, 0] = da0
        hist_a[h, 1] = da1
        hist_a[h, 2] = da2
        hist_a[h, 3] = hist_a[h, 3] - b0 - s * da0
        hist_a[h, 4] = hist_a[h, 4] - b1 - s * da1
        hist_a[h, 5] = hist_a[h, 5] - b2 - s * da2
    da0, da1, da2 = acc[ACC_DV] - a0, acc[ACC_DV + 1] - a1, acc[ACC_DV + 2] - a2
    acc[ACC_DV] = da0
    acc[ACC_DV + 1] = da1
    acc[ACC_DV + 2] = da2
    acc[ACC_DB] = acc[ACC_DB] - b0 - s * da0
    acc[ACC_DB + 1] = acc[ACC_DB + 1] - b1 - s * da1
    acc[ACC_DB + 2] = acc[ACC_DB + 2] - b2 - s * da2
    iv[MIV_T_V0] = t_e


@njit(cache=True)
def _hist_find(iv, hist_t, t_us):
    """Ring slot whose time is nearest to t_us, or −1 if t_us is older than the oldest sample."""
    nh = hist_t.shape[0]
    cnt = iv[IV_COUNT]
    if cnt == 0:
        return -1
    tail = (iv[IV_HEAD] - cnt) % nh
    if t_us < hist_t[tail]:
        return -1
    lo = 0                      # invariant: time(lo) ≤ t_us
    hi = cnt - 1
    if hist_t[(tail + hi) % nh] <= t_us:
        return (tail + hi) % nh
    while hi - lo > 1:          # time(hi) > t_us
        mid = (lo + hi) // 2
        if hist_t[(tail + mid) % nh] <= t_us:
            lo = mid
        else:
            hi = mid
    s_lo = (tail + lo) % nh
    s_hi = (tail + hi) % nh
    if hist_t[s_hi] - t_us < t_us - hist_t[s_lo]:
        return s_hi
    return s_lo


# --------------------------------------------------------------------------------------------
# one fusion
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _grav_inputs(prm, iv, t_us):
    """Effective kinematic input of the gravity model at t_us (zero if none or stale).

    Velocity fixes that stopped (an outage) leave the body velocity of the last one (held in the
    ``kin_v_b`` slots by mekf_velocity_fix): the plain updates then use ω × v_b, which holds in a
    steady turn, rather than nothing (counted as stale all the same)."""
    zero = prm.dtype.type(0.0)
    for k in range(3):
        prm[MPRM_GRAV_A_N + k] = zero
        prm[MPRM_GRAV_V_B + k] = zero
    mode = iv[MIV_KIN_MODE]
    if mode == KIN_NONE:
        return
    if t_us - iv[MIV_T_KIN] > iv[MIV_KIN_TIMEOUT]:     # (KIN_VEL_*: its fixes stopped)
        iv[MIV_N_KIN_STALE] += 1
        if mode == KIN_VEL_NED:
            for k in range(3):
                prm[MPRM_GRAV_V_B + k] = prm[MPRM_KIN_V_B + k]
        return
    if mode == KIN_A_NED:
        for k in range(3):
            prm[MPRM_GRAV_A_N + k] = prm[MPRM_KIN_A_NED + k]
    elif mode == KIN_V_BODY:
        for k in range(3):
            prm[MPRM_GRAV_V_B + k] = prm[MPRM_KIN_V_B + k]


@njit(cache=True)
def mekf_fuse(x, P, prm, lay, iv, acc, hist_t, hist_q, st, hcols, var_min, var_max, wv,
              kind, t_us, z, r):
    """Fuse one measurement sampled at t_us ≤ the filter time. Returns a FUSE_* code, or −1 (late).

    Kinds: MEAS_GRAVITY (z = specific force, m/s², body), MEAS_MAG (gauss, body), MEAS_HEADING (rad).
    ``wv`` is the tuple of work views from ``_views``.
    """
    n = P.shape[0]
    nx = x.shape[0]
    S, G, HP, Kt, Bt, u, y, Hc, dx, R, D, E, C, q1, q2, xs, zt, rr, Hd = wv
    ia, ea, eg = lay[2 * BLK_ATT], lay[2 * BLK_ATT + 1], lay[2 * BLK_BG + 1]
    t_now = iv[IV_T_LAST]
    delayed = False
    slot = 0
    if t_us < t_now:
        slot = _hist_find(iv, hist_t, t_us)
        if slot < 0:
            iv[IV_MEAS_LATE] += 1
            return RET_REJECTED
        delayed = slot != (iv[IV_HEAD] - 1) % hist_t.shape[0]
    for k in range(nx):
        xs[k] = x[k]
    if delayed:
        # ΔQ = q_dr(t_s)⁻¹ ⊗ q_dr(t)  (gyro rotation from t_s to now) → q1, R(ΔQ) → D
        q2[0] = hist_q[slot, 0]
        q2[1] = -hist_q[slot, 1]
        q2[2] = -hist_q[slot, 2]
        q2[3] = -hist_q[slot, 3]
        quat_mul(q2, acc[ACC_QDR:ACC_QDR + 4], q1)
        quat_to_rot(q1, D)
        # q̂_s = q̂ ⊗ ΔQ⁻¹
        q1[1] = -q1[1]
        q1[2] = -q1[2]
        q1[3] = -q1[3]
        quat_mul(x[ia:ia + 4], q1, xs[ia:ia + 4])
    if kind == MEAS_GRAVITY or kind == KIND_GRAV_WINDOW:   # kinematic inputs (prm grav_*) set by the caller
        m, nh = gravity_model(xs, lay, prm, z, y, Hc, hcols, R)
        ng = prm[MPRM_ACCEL_NORM_GATE]
        if kind == KIND_GRAV_WINDOW:
            ng = prm.dtype.type(0.0)    # compensated with its own noise model: the χ² gate is the test
            # z is a mean over [t₁, t₂] referred to t₂ by the gyro: a bias error δb_g rotates sample j
            # by −δb_g (t₂ − t_j), so z = h(x) + [m]× δb_g  (m from the window's first moment)
            w0, w1, w2 = acc[ACC_MWIN], acc[ACC_MWIN + 1], acc[ACC_MWIN + 2]
            zero = x.dtype.type(0.0)
            for k in range(3):
                hcols[nh + k] = eg + k
            Hc[0, nh], Hc[0, nh + 1], Hc[0, nh + 2] = zero, -w2, w1
            Hc[1, nh], Hc[1, nh + 1], Hc[1, nh + 2] = w2, zero, -w0
            Hc[2, nh], Hc[2, nh + 1], Hc[2, nh + 2] = -w1, w0, zero
            nh += 3
            kind = MEAS_GRAVITY
        gate = prm[MPRM_GATE_GRAVITY]
        if ng > prm.dtype.type(0.0):
            nz = np.sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2])
            h0, h1, h2 = z[0] - y[0], z[1] - y[1], z[2] - y[2]
            dn = abs(nz - np.sqrt(h0 * h0 + h1 * h1 + h2 * h2))
            if dn > ng:
                rec = st[MEAS_GRAVITY]
                rec.t_us = t_us
                rec.dim = 3
                rec.fused = False
                rec.rejected = True
                rec.flags = FUSE_REJECT_ACCEL_NORM
                rec.test_ratio = dn / ng
                for i in range(3):
                    rec.innov[i] = y[i]
                rec.n_rejected += 1
                iv[MIV_N_NORM_GATED] += 1
                return FUSE_REJECT_ACCEL_NORM
    elif kind == MEAS_MAG:
        m, nh = mag_model(xs, lay, prm, z, y, Hc, hcols, R)
        gate = prm[MPRM_GATE_MAG]
    elif kind == KIND_MAG_HEADING:
        m, nh = mag_heading_model(xs, lay, prm, z, y, Hc, hcols, R)
        gate = prm[MPRM_GATE_HEADING]
        kind = MEAS_HEADING
    else:
        m, nh = heading_model(xs, lay, prm, z, y, Hc, hcols, R)
        gate = prm[MPRM_GATE_HEADING]
    if delayed:
        # H_θ = H_θ,s R(ΔQ),  H_b = H_b,s + Δt H_θ,s R(ΔQ)  (dense over all n error states)
        dts = x.dtype.type(t_now - hist_t[slot]) * x.dtype.type(1e-6)
        zero = x.dtype.type(0.0)
        for i in range(m):
            for c in range(n):
                Hd[i, c] = zero
            for c in range(nh):
                Hd[i, hcols[c]] += Hc[i, c]
        for i in range(m):
            for c in range(n):
                Hc[i, c] = Hd[i, c]
            for k in range(3):
                s = Hd[i, ea] * D[0, k] + Hd[i, ea + 1] * D[1, k] + Hd[i, ea + 2] * D[2, k]
                Hc[i, ea + k] = s
                Hc[i, eg + k] += dts * s
        for c in range(n):
            hcols[c] = c
        nh = n
    code = kalman_update(P, y, Hc, hcols, nh, r, m, gate, var_min, var_max,
                         dx, S, G, HP, Kt, Bt, u, st, kind, t_us)
    if code == 0:
        mekf_inject(x, dx, P, lay, q1, q2)
    return code


# --------------------------------------------------------------------------------------------
# packed entry points: what the Python class and the benchmark call
# --------------------------------------------------------------------------------------------
# The dispatcher unboxes every argument on every call from Python: ~0.2–0.3 µs per plain array and
# ~0.6 µs for a structured (record) array (measured here), so a 17-array signature costs 3–5 µs per
# call before any arithmetic. The class therefore keeps every float array as a view of one flat
# buffer ``fb`` (matrices n_cols(n) wide) and every int64 array -- including the status records,
# reinterpreted with ``.view(status_dtype(dtype))`` -- as a view of one ``ib``, laid out by
# layout.MEKF_PACK (the PackPlan of every filter). The kernels carve the same views back from the
# plan's header at the start of ``ib`` with kernel_common's intrinsic views (~6 ns, no reshape).
# The two entry points (``mekf_step``, ``mekf_run_batch``) are compiled with ``_nrt=False``: the
# arrays they receive then carry no NRT meminfo, so the ~40 views carved per call and every view
# the callees take cost no atomic reference counting (measured here: ~50 ns per view with it, the
# difference between 0.3 and 1.3 µs for a predict). Nothing in the MEKF allocates; with NRT off
# an allocation in these two functions would not even compile.
# The packed arrays: layout.MEKF_PACK, the PackPlan every filter uses (one float buffer ``fb``, one
# int64 buffer ``ib``). The matrices keep the row blocks × n_cols(n) shape of the former 2-D buffer.
_S = MEKF_PACK.slot
S_X, S_PRM, S_ACC, S_WK, S_VMIN, S_VMAX = (_S[k] for k in ("x", "prm", "acc", "wk", "var_min", "var_max"))
S_P, S_HQ, S_MQZ, S_MQR, S_WM, S_HA = (_S[k] for k in ("P", "hist_q", "mq_z", "mq_r", "wm", "hist_a"))
S_LAY, S_IV, S_HT, S_MQT, S_MQK, S_HC, S_ST = (_S[k] for k in ("lay", "iv", "hist_t", "mq_t", "mq_k", "hcols",
                                                                 "status"))
S_ATT, S_AH = _S["attempts"], _S["attempt_head"]


def buffer_shapes(n: int, nx: int, n_params: int, n_ints: int, n_lay: int, history: int, n_meas: int,
                  n_status: int, dtype) -> dict[str, tuple[int, ...]]:
    """Shapes of the packed arrays for MEKF_PACK.allocate (matrices: rows × n_cols(n))."""
    nc = n_cols(n)
    return {"x": (nx,), "prm": (n_params,), "acc": (ACC_LEN,), "wk": (work_len(n, nx),), "var_min": (n,),
            "var_max": (n,), "P": (n, nc), "hist_q": (history, nc), "mq_z": (n_meas, nc), "mq_r": (n_meas, nc),
            "wm": (work_rows(n), nc), "hist_a": (history, nc), "lay": (n_lay,), "iv": (n_ints,),
            "hist_t": (history,), "mq_t": (n_meas,), "mq_k": (n_meas,), "hcols": (MAX_HCOLS,),
            "status": (status_words(n_status, dtype),),
            "attempts": (attempt_words(ATTEMPT_RING_LEN, dtype),), "attempt_head": (AH_LEN,)}


@njit(cache=True, _nrt=False, inline="always")   # inlined into the _nrt=False entry points only
def _unpack(fb, ib):
    """The kernel arrays as views of the packed buffers (the intrinsic views of kernel_common:
    no reshape, no reference counting)."""
    x = fvec_nonrt(fb, ib, S_X)
    P = fmat_nonrt(fb, ib, S_P)
    wk = fvec_nonrt(fb, ib, S_WK)
    wm = fmat_nonrt(fb, ib, S_WM)
    st = status_view(ivec_nonrt(ib, S_ST), x)
    wv = _views(wk, wm, P.shape[0], x.shape[0])
    return (x, P, fvec_nonrt(fb, ib, S_PRM), ivec_nonrt(ib, S_LAY), ivec_nonrt(ib, S_IV), fvec_nonrt(fb, ib, S_ACC),
            ivec_nonrt(ib, S_HT), fmat_nonrt(fb, ib, S_HQ), fmat_nonrt(fb, ib, S_HA), ivec_nonrt(ib, S_MQT),
            ivec_nonrt(ib, S_MQK), fmat_nonrt(fb, ib, S_MQZ), fmat_nonrt(fb, ib, S_MQR), st, ivec_nonrt(ib, S_HC),
            fvec_nonrt(fb, ib, S_VMIN), fvec_nonrt(fb, ib, S_VMAX), wv, attempt_view(ivec_nonrt(ib, S_ATT), x),
            ivec_nonrt(ib, S_AH))


# --------------------------------------------------------------------------------------------
# the per-IMU-sample step
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _step(x, P, prm, lay, iv, acc, hist_t, hist_q, hist_a, mq_t, mq_k, mq_z, mq_r, st, hcols, var_min, var_max,
          wv, att, ah, t_us, gx, gy, gz, ax, ay, az):
    """One IMU sample on explicit arrays (gx..az already in the filter dtype); see ``mekf_step``.
    Every fusion attempt's status record goes to the attempt ring (att, ah; core/attempts.py)."""
    T = x.dtype.type
    if not imu_sample_ok(prm, gx, gy, gz, ax, ay, az):
        iv[IV_BAD_IMU] += 1
        return RET_REJECTED
    have_t = iv[IV_N_IMU] > 0 or iv[IV_INIT] != 0
    dt_us = t_us - iv[IV_T_LAST]
    if have_t and dt_us <= 0:
        iv[IV_BAD_DT] += 1          # time went backwards or repeated: dropped, filter time kept
        return RET_REJECTED
    gap = have_t and dt_us > iv[IV_MAX_DT]
    iv[IV_T_LAST] = t_us
    iv[IV_N_IMU] += 1
    if iv[IV_INIT] == 0:
        acc[ACC_PF] += ax
        acc[ACC_PF + 1] += ay
        acc[ACC_PF + 2] += az
        acc[ACC_PW] += gx
        acc[ACC_PW + 1] += gy
        acc[ACC_PW + 2] += gz
        iv[MIV_PRE_N] += 1
        return 0

    D, E, C = wv[10], wv[11], wv[12]      # only the views this function uses (each costs a refcount)
    ia, ig = lay[2 * BLK_ATT], lay[2 * BLK_BG]
    zero = T(0.0)
    one = T(1.0)
    dt = T(dt_us) * T(1e-6)
    qg = prm[PRM_GYRO_NOISE] * prm[PRM_GYRO_NOISE] * dt
    qb = prm[PRM_GYRO_BIAS_RW] * prm[PRM_GYRO_BIAS_RW] * dt
    qa = prm[PRM_ACCEL_BIAS_RW] * prm[PRM_ACCEL_BIAS_RW] * dt
    prm[PRM_GYRO_MEAS_X] = gx
    prm[PRM_GYRO_MEAS_X + 1] = gy
    prm[PRM_GYRO_MEAS_X + 2] = gz
    nfused = 0
    if gap:
        # time jump: integrate nothing, grow P for the elapsed time with ω = 0, forget the history
        iv[IV_BAD_DT] += 1
        for i in range(3):
            for j in range(3):
                D[i, j] = one if i == j else zero
        mekf_cov_predict(P, lay, D, E, C, dt, qg, qb, qa)
        _cov_ceiling(P, var_max)
        iv[IV_COUNT] = 0
        iv[MIV_N_HIST_RESET] += 1
        if iv[MIV_KIN_MODE] >= KIN_VEL_NED:
            iv[MIV_KIN_MODE] = KIN_NONE     # no velocity difference across the jump: restart at the next fix
        _hist_push(iv, hist_t, hist_q, hist_a, t_us, acc)
        iv[MIV_GRAV_N] = 0
        for k in range(6):
            acc[ACC_F + k] = zero
    else:
        # ---- predict: q ← q ⊗ Exp(ω dt), q_dr likewise, P ← F P Fᵀ + Q_d (scalar quaternions) ----
        w0, w1, w2 = gx - x[ig], gy - x[ig + 1], gz - x[ig + 2]
        ew, ex, ey, ez = quat_exp_s(x, w0 * dt, w1 * dt, w2 * dt)
        pw, px, py, pz = quat_mul_s(x[ia], x[ia + 1], x[ia + 2], x[ia + 3], ew, ex, ey, ez)
        nq = one / np.sqrt(pw * pw + px * px + py * py + pz * pz)
        x[ia] = pw * nq
        x[ia + 1] = px * nq
        x[ia + 2] = py * nq
        x[ia + 3] = pz * nq
        pw, px, py, pz = quat_mul_s(acc[ACC_QDR], acc[ACC_QDR + 1], acc[ACC_QDR + 2], acc[ACC_QDR + 3],
                                    ew, ex, ey, ez)
        nq = one / np.sqrt(pw * pw + px * px + py * py + pz * pz)
        acc[ACC_QDR] = pw * nq
        acc[ACC_QDR + 1] = px * nq
        acc[ACC_QDR + 2] = py * nq
        acc[ACC_QDR + 3] = pz * nq
        # ---- while velocity fixes come: the specific force integrated in the dead-reckoned frame,
        #      A += R(q_dr,mid) f Δt, B += (t − t₀) R(q_dr,mid) f Δt, with R(q_dr,mid) f ≈ R(q_dr)(f − ½Δt ω × f)
        #      (mid-interval attitude: f is the mean over the interval ending now). Off otherwise.
        fresh_v = iv[MIV_KIN_MODE] >= KIN_VEL_NED and t_us - iv[MIV_T_KIN] <= iv[MIV_KIN_TIMEOUT]
        if fresh_v:
            hdt = T(0.5) * dt
            fm0 = ax - hdt * (w1 * az - w2 * ay)
            fm1 = ay - hdt * (w2 * ax - w0 * az)
            fm2 = az - hdt * (w0 * ay - w1 * ax)
            d00, d01, d02, d10, d11, d12, d20, d21, d22 = quat_rot_s(x, acc[ACC_QDR], acc[ACC_QDR + 1],
                                                                     acc[ACC_QDR + 2], acc[ACC_QDR + 3])
            g0 = (d00 * fm0 + d01 * fm1 + d02 * fm2) * dt
            g1 = (d10 * fm0 + d11 * fm1 + d12 * fm2) * dt
            g2 = (d20 * fm0 + d21 * fm1 + d22 * fm2) * dt
            tau = T(t_us - iv[MIV_T_V0]) * T(1e-6)
            acc[ACC_DV] += g0
            acc[ACC_DV + 1] += g1
            acc[ACC_DV + 2] += g2
            acc[ACC_DB] += tau * g0
            acc[ACC_DB + 1] += tau * g1
            acc[ACC_DB + 2] += tau * g2
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_rot_s(x, ew, ex, ey, ez)
        D[0, 0], D[0, 1], D[0, 2] = r00, r01, r02
        D[1, 0], D[1, 1], D[1, 2] = r10, r11, r12
        D[2, 0], D[2, 1], D[2, 2] = r20, r21, r22
        mekf_cov_predict(P, lay, D, E, C, dt, qg, qb, qa)
        _hist_push(iv, hist_t, hist_q, hist_a, t_us, acc)
        # ---- accelerometer window, kept in the current body frame: Σ ← Dᵀ Σ + f ----
        s0, s1, s2 = acc[ACC_F], acc[ACC_F + 1], acc[ACC_F + 2]
        acc[ACC_F] = r00 * s0 + r10 * s1 + r20 * s2 + ax
        acc[ACC_F + 1] = r01 * s0 + r11 * s1 + r21 * s2 + ay
        acc[ACC_F + 2] = r02 * s0 + r12 * s1 + r22 * s2 + az
        acc[ACC_W] += gx
        acc[ACC_W + 1] += gy
        acc[ACC_W + 2] += gz
        iv[MIV_GRAV_N] += 1
        every = iv[MIV_GRAV_EVERY]
        if every > 0 and iv[MIV_GRAV_N] >= every and fresh_v:
            # fresh velocity fixes: the tilt comes from their differences (mekf_velocity_fix), and
            # an uncompensated window would drag a turn toward wings-level; drop the window
            iv[MIV_GRAV_N] = 0
            for k in range(6):
                acc[ACC_F + k] = zero
        elif every > 0 and iv[MIV_GRAV_N] >= every:
            inv = one / T(iv[MIV_GRAV_N])
            zt, rr = wv[16], wv[17]
            for k in range(3):
                zt[k] = acc[ACC_F + k] * inv
                prm[PRM_GYRO_MEAS_X + k] = acc[ACC_W + k] * inv
            sa = prm[MPRM_ACCEL_SIGMA]
            for k in range(3):
                rr[k] = sa * sa
            iv[MIV_GRAV_N] = 0
            for k in range(6):
                acc[ACC_F + k] = zero
            kg = np.int64(MEAS_GRAVITY)     # a plain int64, not a literal: one compiled mekf_fuse
            _grav_inputs(prm, iv, t_us)
            mekf_fuse(x, P, prm, lay, iv, acc, hist_t, hist_q, st, hcols, var_min, var_max, wv,
                      kg, t_us, zt, rr)
            attempt_capture(att, ah, st)
            nfused += 1

    # ---- queued measurements whose sample time has been reached, oldest first ----
    while iv[MIV_MQ_COUNT] > 0:
        best = queue_oldest_due(mq_t, mq_k, t_us)
        if best < 0:
            break
        if mq_k[best] == MEAS_GRAVITY:
            _grav_inputs(prm, iv, mq_t[best])
        mekf_fuse(x, P, prm, lay, iv, acc, hist_t, hist_q, st, hcols, var_min, var_max, wv,
                  mq_k[best], mq_t[best], mq_z[best], mq_r[best])
        attempt_capture(att, ah, st)
        mq_k[best] = -1
        iv[MIV_MQ_COUNT] -= 1
        nfused += 1
    return nfused


@njit(cache=True, _nrt=False)
def mekf_step(fb, ib, t_us, gyro, accel):
    """Accept one IMU sample (sample time t_us, gyro rad/s, specific force m/s², body FRD).

    Predicts (attitude and covariance), fuses the window-mean accelerometer as gravity every
    ``grav_every`` samples, then every queued measurement whose sample time has been reached.
    Returns the number of fusions attempted (≥ 0), or −1 if the sample was rejected (non-finite,
    out of range, or dt ≤ 0; counted, nothing else changes). gyro/accel: float64 3-vectors.
    """
    x, P, prm, lay, iv, acc, hist_t, hist_q, hist_a, mq_t, mq_k, mq_z, mq_r, st, hcols, var_min, var_max, wv, att, \
        ah = _unpack(fb, ib)
    T = x.dtype.type
    return _step(x, P, prm, lay, iv, acc, hist_t, hist_q, hist_a, mq_t, mq_k, mq_z, mq_r, st, hcols, var_min, var_max,
                 wv, att, ah, t_us, T(gyro[0]), T(gyro[1]), T(gyro[2]), T(accel[0]), T(accel[1]), T(accel[2]))


@njit(cache=True)
def mekf_push_meas(iv, hist_t, mq_t, mq_k, mq_z, mq_r, kind, t_us, z, r, m):
    """Queue a measurement with its sample time. Returns 0, or −1 late, −2 queue full, −3 bad.

    Kinds and sizes: mag (3, gauss), gravity (3, m/s²), heading with 1 value (rad, true north) or
    with 3 values (the raw body field in gauss: magnetic heading, variance in rad² in r[0]).
    """
    ok = (kind == MEAS_MAG and m == 3) or (kind == MEAS_HEADING and (m == 1 or m == 3)) \
        or (kind == MEAS_GRAVITY and m == 3)
    if not ok:
        iv[IV_MEAS_BAD] += 1
        return -3
    tag = kind
    if kind == MEAS_HEADING and m == 3:
        tag = KIND_MAG_HEADING
    if iv[IV_INIT] != 0 and iv[IV_COUNT] > 0:
        if t_us < hist_t[ring_tail(iv, hist_t.shape[0])]:
            iv[IV_MEAS_LATE] += 1
            return -1
    if queue_put(mq_t, mq_k, mq_z, mq_r, tag, t_us, z, r, m) < 0:
        iv[IV_MEAS_FULL] += 1
        return -2
    iv[MIV_MQ_COUNT] += 1
    return 0


@njit(cache=True)
def mekf_set_kinematics(prm, iv, mode, t_us, v0, v1, v2):
    """Set the kinematic input of the tilt update: mode 1 a_ned (m/s²), 2 v_b (m/s), 0 none."""
    T = prm.dtype.type
    iv[MIV_KIN_MODE] = mode
    iv[MIV_T_KIN] = t_us
    if mode == KIN_A_NED:
        prm[MPRM_KIN_A_NED] = T(v0)
        prm[MPRM_KIN_A_NED + 1] = T(v1)
        prm[MPRM_KIN_A_NED + 2] = T(v2)
    elif mode == KIN_V_BODY:
        prm[MPRM_KIN_V_B] = T(v0)
        prm[MPRM_KIN_V_B + 1] = T(v1)
        prm[MPRM_KIN_V_B + 2] = T(v2)


@njit(cache=True, _nrt=False)
def mekf_velocity_fix(fb, ib, t_us, v0, v1, v2, var_v, var_f, window_us):
    """A velocity fix v_ned (m/s, variance ``var_v`` per axis) sampled at t_us ≤ the filter time.

    The tilt reference of a moving vehicle, with no assumption about its motion. Between two fixes
    at t₁ < t₂ the specific force integrates to the velocity change:
        ∫ R f dt = v₂ − v₁ − g_n (t₂ − t₁),
    and the gyro knows the attitude over [t₁, t₂] relative to its value at t₂. So the mean specific
    force over the interval, expressed in the body frame at t₂ from the dead-reckoned attitude
    history (ΔV sums in the q_dr frame, rotated by R(q_dr(t₂))ᵀ),
        z = R(q_dr(t₂))ᵀ (ΔV(t₂) − ΔV(t₁)) / (t₂ − t₁),
    is the gravity model's measurement with the kinematic acceleration a_n = (v₂ − v₁)/(t₂ − t₁),
        h(x) = R(q(t₂))ᵀ (a_n − g_n),
    fused as a delayed measurement at t₂ against the filter's attitude at t₂ (mekf_fuse). It is
    exact through roll-in, roll-out and speed changes, unlike ω × v (steady turn only). The gyro
    bias enters only through the interval's own rotation: sample j is referred to t₂ by the gyro,
    so a bias error δb_g turns it by −δb_g (t₂ − t_j), i.e. z = h(x) + [m]× δb_g with the lever
    m = R_dr(t₂)ᵀ Σ (t₂ − t_j) g_j / Δt (from the first moment B of the sums; ~Δt/2 · f), not
    through a 50 m/s lever arm as with ω × v_b. One approximation: the accelerometer bias is taken
    as constant in the body frame at t₂, while the body turns by ω Δt within the interval
    (|b_a| ω Δt / 2: 4 mm/s² in a roll-in, two orders below the velocity noise).
    Noise per axis: (var_v(t₁) + var_v(t₂))/Δt² + ``var_f`` (what the accelerometer model leaves
    out: vibration, and the bias when there is no accelerometer-bias state; the white
    accelerometer noise over Δt is far below either).

    The ΔV sums run only while fixes come: the first fix (or the first after a time jump, an
    initialisation, another kinematic input, or a gap longer than ``kin_timeout_us``) starts
    them, the next one sampled after that opens an interval, the one after fuses. Fixes stamped
    later than the filter time are refused (n_meas_bad), fixes older than the history are late
    (n_meas_late); both stop the sums. While fixes keep coming the plain window-mean tilt
    updates are not made.

    Interval length: a difference is fused once its interval reaches ``window_us``; the fixes in
    between just keep it fresh. The fixes' white velocity noise enters as 2σ_v²/Δt² and
    consecutive differences share a fix (correlation −½, which an update treating them as
    independent cannot use), so longer intervals carry more information per second; in the SITL
    cruise they did not help (the first tilt updates come later, 1 s: same median, 2 s: worse),
    so the default fuses every 5 Hz fix.
    Returns the FUSE_* code of the fusion (≥ 0), −2 if the fix only started the sums or an
    interval, −3 if it fell inside the current one, or −1 if it was refused or late.
    """
    x, P, prm, lay, iv, acc, hist_t, hist_q, hist_a, mq_t, mq_k, mq_z, mq_r, st, hcols, var_min, var_max, wv, att, \
        ah = _unpack(fb, ib)
    T = x.dtype.type
    if iv[IV_INIT] == 0:
        return RET_REJECTED
    if t_us > iv[IV_T_LAST]:
        iv[IV_MEAS_BAD] += 1
        if iv[MIV_KIN_MODE] >= KIN_VEL_NED:
            iv[MIV_KIN_MODE] = KIN_NONE
        return RET_REJECTED
    slot = _hist_find(iv, hist_t, t_us)
    if slot < 0:
        iv[IV_MEAS_LATE] += 1
        if iv[MIV_KIN_MODE] >= KIN_VEL_NED:
            iv[MIV_KIN_MODE] = KIN_NONE
        return RET_REJECTED
    t2 = hist_t[slot]
    mode = iv[MIV_KIN_MODE]
    fresh = mode >= KIN_VEL_NED and 0 < t2 - iv[MIV_T_KIN] <= iv[MIV_KIN_TIMEOUT]
    if not fresh:
        # first fix, or after a stop (time jump, stale fixes, another kinematic input): the ΔV sums
        # start now, at the newest sample; the first fix sampled from here on opens an interval
        t_now = iv[IV_T_LAST]
        newest = (iv[IV_HEAD] - 1) % hist_t.shape[0]
        for k in range(6):
            acc[ACC_DV + k] = T(0.0)
            hist_a[newest, k] = T(0.0)
        iv[MIV_T_V0] = t_now
        iv[MIV_T_KIN] = t2
        iv[MIV_KIN_MODE] = KIN_VEL_ARMED
        return RET_STARTED
    if mode == KIN_VEL_ARMED and t2 < iv[MIV_T_V0]:
        iv[MIV_T_KIN] = t2              # sampled before the sums started (latency > fix period)
        return RET_STARTED
    if mode == KIN_VEL_NED and t2 - iv[MIV_T_V0] < window_us:
        iv[MIV_T_KIN] = t2              # the interval goes on (and the fixes are fresh)
        return RET_WAIT
    code = RET_STARTED
    if mode == KIN_VEL_NED:
        R, zt, rr = wv[9], wv[16], wv[17]
        dts = T(t2 - iv[MIV_T_V0]) * T(1e-6)
        inv = T(1.0) / dts      # (the sums' epoch t₀ is this interval's start: A₁ = B₁ = 0)
        quat_to_rot(hist_q[slot], R)
        # z = R_dr(t₂)ᵀ A₂/Δt; lever m = R_dr(t₂)ᵀ Σ (t₂ − t_j) g_j / Δt = R_dr(t₂)ᵀ (Δt A₂ − B₂)/Δt
        d0, d1, d2 = hist_a[slot, 0] * inv, hist_a[slot, 1] * inv, hist_a[slot, 2] * inv
        e0, e1, e2 = hist_a[slot, 0] - hist_a[slot, 3] * inv, hist_a[slot, 1] - hist_a[slot, 4] * inv, \
            hist_a[slot, 2] - hist_a[slot, 5] * inv
        for k in range(3):
            zt[k] = R[0, k] * d0 + R[1, k] * d1 + R[2, k] * d2
            acc[ACC_MWIN + k] = R[0, k] * e0 + R[1, k] * e1 + R[2, k] * e2
        prm[MPRM_GRAV_A_N] = (T(v0) - acc[ACC_V0]) * inv
        prm[MPRM_GRAV_A_N + 1] = (T(v1) - acc[ACC_V0 + 1]) * inv
        prm[MPRM_GRAV_A_N + 2] = (T(v2) - acc[ACC_V0 + 2]) * inv
        for k in range(3):
            prm[MPRM_GRAV_V_B + k] = T(0.0)
            rr[k] = (acc[ACC_V0_VAR] + T(var_v)) * inv * inv + T(var_f)
        kg = np.int64(KIND_GRAV_WINDOW)
        code = mekf_fuse(x, P, prm, lay, iv, acc, hist_t, hist_q, st, hcols, var_min, var_max, wv,
                         kg, t2, zt, rr)
        attempt_capture(att, ah, st)
    # the body velocity at t₂, v_b = R(q̂(t₂))ᵀ v, held for an outage (_grav_inputs):
    # q̂(t₂) = q̂ ⊗ ΔQ⁻¹, ΔQ = q_dr(t₂)⁻¹ ⊗ q_dr(now)
    q1, q2, R = wv[13], wv[14], wv[9]
    q2[0] = hist_q[slot, 0]
    q2[1] = -hist_q[slot, 1]
    q2[2] = -hist_q[slot, 2]
    q2[3] = -hist_q[slot, 3]
    quat_mul(q2, acc[ACC_QDR:ACC_QDR + 4], q1)
    q1[1] = -q1[1]
    q1[2] = -q1[2]
    q1[3] = -q1[3]
    ia = lay[2 * BLK_ATT]
    quat_mul(x[ia:ia + 4], q1, q2)
    quat_to_rot(q2, R)
    for k in range(3):
        prm[MPRM_KIN_V_B + k] = R[0, k] * T(v0) + R[1, k] * T(v1) + R[2, k] * T(v2)
    # this fix starts the next interval: the epoch of the ΔV sums moves to it
    _dv_rebase(iv, acc, hist_a, slot, t2)
    acc[ACC_V0] = T(v0)
    acc[ACC_V0 + 1] = T(v1)
    acc[ACC_V0 + 2] = T(v2)
    acc[ACC_V0_VAR] = T(var_v)
    iv[MIV_T_KIN] = t2
    iv[MIV_KIN_MODE] = KIN_VEL_NED
    return code


@njit(cache=True)
def mekf_start(x, iv, acc, hist_t, hist_q, hist_a, lay, t_us):
    """Mark the filter initialised with its state valid at sample time t_us; restart the history
    (and the velocity-difference intervals)."""
    ia = lay[2 * BLK_ATT]
    zero = x.dtype.type(0.0)
    iv[IV_T_LAST] = t_us
    iv[IV_INIT] = 1
    iv[IV_COUNT] = 0
    iv[IV_HEAD] = 0
    iv[MIV_GRAV_N] = 0
    for k in range(6):
        acc[ACC_F + k] = zero
    for k in range(4):
        acc[ACC_QDR + k] = x[ia + k]
    for k in range(ACC_DV, ACC_LEN):
        acc[k] = zero
    iv[MIV_T_V0] = t_us
    if iv[MIV_KIN_MODE] >= KIN_VEL_NED:
        iv[MIV_KIN_MODE] = KIN_NONE
    _hist_push(iv, hist_t, hist_q, hist_a, t_us, acc)


@njit(cache=True, _nrt=False)
def mekf_run_batch(fb, ib, t_arr, gyro, accel, q_out):
    """N predict (+ update) steps inside one compiled call over preallocated arrays (benchmark case).

    t_arr (N) int64 µs, gyro and accel (N×3, float64), q_out (N×4, or 0×4 to record nothing). With
    ``grav_every`` = 1 every step is a predict plus a 3-D gravity update. Returns fusions attempted.
    The views are carved once per call, not per sample.
    """
    x, P, prm, lay, iv, acc, hist_t, hist_q, hist_a, mq_t, mq_k, mq_z, mq_r, st, hcols, var_min, var_max, wv, att, \
        ah = _unpack(fb, ib)
    T = x.dtype.type
    ia = lay[2 * BLK_ATT]
    rec = q_out.shape[0] >= t_arr.shape[0]
    nf = 0
    for k in range(t_arr.shape[0]):
        r = _step(x, P, prm, lay, iv, acc, hist_t, hist_q, hist_a, mq_t, mq_k, mq_z, mq_r, st, hcols, var_min,
                  var_max, wv, att, ah, t_arr[k], T(gyro[k, 0]), T(gyro[k, 1]), T(gyro[k, 2]),
                  T(accel[k, 0]), T(accel[k, 1]), T(accel[k, 2]))
        if r > 0:
            nf += r
        if rec:
            for j in range(4):
                q_out[k, j] = x[ia + j]
    return nf
