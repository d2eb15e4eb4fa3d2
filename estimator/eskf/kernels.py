"""ESKF kernels: right (body-frame) attitude error, q = q̂ ⊗ Exp(δθ). Numba, dtype-generic.

Nominal state (storage, see layout.py): q_nb [w,x,y,z], v_ned_mps, p_ned_m, b_gyr_rps,
b_acc_mps2, then optional b_mag_gauss (body), b_baro_m, b_gnss_ned_m.
Error state: δθ, δv, δp, δb_g, δb_a, [δb_mag, δb_baro, δb_gnss].

Continuous error dynamics (ω = ω_m − b_g, f = f_m − b_a, R = R(q̂)):
    δθ̇ = −[ω]× δθ − δb_g − n_g          δv̇ = −R [f]× δθ − R δb_a − R n_a
    δṗ  = δv                            δḃ_g = n_bg,  δḃ_a = n_ba,  δḃ_mag = n_m,  δḃ_baro = n_b
    δḃ_gnss = −δb_gnss / τ + n_gm       (first-order Gauss-Markov)
Discrete (over the covariance interval Δt, with means of ω and f):
    F_θθ = Exp(−ω Δt) = R(ωΔt)ᵀ, F_θbg = −I Δt, F_vθ = −R [f]× Δt, F_vba = −R Δt, F_pv = I Δt
    P ← F P Fᵀ + Q_d,  Q_d = diag(σ_g², σ_a², σ_bg², σ_ba², ...)·Δt  (GM: σ²(1 − e^{−2Δt/τ}))
F is applied by blocks (F's sparsity), never as a dense n×n product.

Delayed fusion (PX4 EKF2's fusion horizon, core/horizon.py's engine): the filter state ``x, P``
lives ``delay_us`` behind the newest IMU sample. IMU samples wait in the engine's ring buffer;
measurements wait in its queue tagged with their own sample time and are fused when the horizon
reaches that time; an IMU gap is bridged in pieces that stop at every queued measurement inside
it (``split_gaps`` = 1). ``eskf_step`` is the engine's driver: the engine says what is due, this
module does the arithmetic. The published current-time state ``xo`` is ``x`` propagated through
the buffered IMU samples: it is recomputed exactly after each fusion (not blended as PX4's
output-predictor does) and advanced by one sample otherwise.
"""

import numpy as np
from numba import njit

from estimator.core.attempts import attempt_capture, attempt_view
from estimator.core.horizon import (
    HZ_DONE,
    HZ_FLUSH,
    HZ_FUSE,
    HZ_SAMPLE,
    hz_accept,
    hz_fused,
    hz_next,
    hz_push,
    hz_replay,
    hz_start,
)
from estimator.core.kernel_common import (
    add_bias_noise,
    fmat,
    fmat_nonrt,
    fvec,
    fvec_nonrt,
    ivec,
    ivec_nonrt,
    status_view,
)
from estimator.core.layout import BLK_ATT, BLK_BA, BLK_BG, BLK_COMP, BLK_GNSSB, BLK_POS, BLK_VEL, ESKF_PACK
from estimator.core.params import (
    IV_COUNT,
    IV_COV_N,
    IV_DECIM,
    IV_MAG_MODE,
    IV_N_COVP,
    PRM_ACCEL_NOISE,
    PRM_GAP_ACCEL,
    PRM_GAP_RATE,
    PRM_GATE0,
    PRM_GNSS_BIAS_TAU,
    PRM_GRAVITY,
    PRM_GYRO_MEAS_X,
    PRM_GYRO_NOISE,
    PRM_ITERATED,
    PRM_SECOND_ORDER,
)
from estimator.core.so3 import quat_exp_s, quat_expm1_s, quat_mul_s, quat_rot_s
from estimator.core.status import MEAS_GNSS_POS, MEAS_MAG
from estimator.eskf.aid_control import aid_start, gnss_control, is_gnss, mag_control, mag_fallback_fuse
from estimator.eskf.iterated_update import fuse_plain, iekf_applies, iekf_fuse, it_rows
from estimator.eskf.second_order import second_order_means

MAX_HCOLS = 12
IMU_COLS = 6         # IMU ring rows: gyro (3), accel (3); the gap flags are the engine's imu_f
ACC_LEN = 7          # Σω (3), Σf (3), Σdt


WORK_ROWS = 41       # rows of the plain update; the iterated update's rows follow (eskf.iterated_update.it_rows)

# ``iterated``, the last argument of the kernels that can fuse, selects what is compiled, not what
# runs: None compiles the single-step update only (numba prunes ``iterated is not None`` on a None
# argument before typing, so iekf_fuse and its ~15 kernels are never compiled for the plain
# ESKF); an int compiles the iterated update in, and prm[iterated] chooses it at run time.
# Eskf passes None unless its config is iterated.
# Compile time: numba re-optimises every callee's code again inside each compiled caller (it links
# the callees' modules in and runs the whole LLVM pipeline once per compiled function), so each
# level of wrappers costs a full pass over everything below it. The functions with a single
# compiled caller (eskf_step in eskf_imu, the horizon engine's hz_*, _unpack_nonrt, eskf_push_meas, eskf_start,
# eskf.iterated_update.fuse_plain and _model, _work_views, gap_cov, horizon_mean_terms, the small helpers
# of update.py and of eskf/aid_control.py) are inlined at the numba IR level instead. fuse_one stays
# a compiled function: the pruning of ``iterated`` happens there, on its own argument. Inlining is
# not free either: numba copies the callee's IR (and redoes its own inlining) at every inlined
# call site, so a large callee with several sites (_fuse_controlled, called once in eskf_step but
# eskf_step is inlined into eskf_imu and eskf_run_batch; mag_fallback_fuse) stays compiled. The
# engine's reverse communication gives eskf_step one fusion site (it had two: the ordinary horizon
# step and the gap bridge each inlined a fuse-due loop). A literal argument (a constant such as a
# MEAS_* kind) to a compiled callee compiles a copy per literal value: pass np.int64(...).


def work_shape(n: int, nx: int = 0) -> tuple[int, int]:
    """Shape of the 2-D float work buffer for an n-state filter with nx nominal values (row blocks,
    see _work_views; the iterated update's rows hold nominal states, hence the width ≥ nx)."""
    return WORK_ROWS + it_rows(n), max(n, nx, MAX_HCOLS)


@njit(cache=True, inline="always")
def _work_views(wk):
    """Row-block views of the 2-D work buffer (row slices of a C array: free, no reshape)."""
    HP = wk[0:6]
    Kt = wk[6:12]
    Bt = wk[12:18]
    S = wk[18:24]
    G = wk[24:30]
    Hc = wk[30:36]
    R = wk[36:39]
    u = wk[39]
    y = wk[40]
    return HP, Kt, Bt, S, G, Hc, R, u, y


@njit(cache=True)
def _dt_s(like, dt_us):
    """Integer µs → seconds in the working dtype (no float64 arithmetic in float32 kernels)."""
    return like.dtype.type(dt_us) * like.dtype.type(1e-6)


# --------------------------------------------------------------------------------------------
# nominal propagation
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def _kahan_add(x, i, c, j, inc):
    """x[i] += inc with the running compensation in c[j] (Kahan): the lost low part is kept.

    Inlined: called with a constant ``j``, numba would compile one specialisation per literal."""
    yk = inc - c[j]
    tk = x[i] + yk
    c[j] = (tk - x[i]) - yk
    x[i] = tk


@njit(cache=True)
def nominal_step(x, lay, prm, g0, g1, g2, a0, a1, a2, dt):
    """Integrate one IMU sample (rates/specific force over (t−dt, t]) into the nominal state x.

    q ← q ⊗ Exp(ω dt);  v ← v + (R(q ⊗ Exp(ω dt/2)) f + g) dt;  p ← p + ½(v_old + v_new) dt
    Every update is applied as an increment with compensated summation (the ``comp`` block):
    q ⊗ Exp(φ) = q + q ⊗ (Exp(φ) − 1), where Exp(φ) − 1 is formed without cancellation.
    """
    ia, iv, ip = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_POS]
    ig, ib = lay[2 * BLK_BG], lay[2 * BLK_BA]
    c = x[lay[2 * BLK_COMP]:]
    half = x.dtype.type(0.5)
    w0, w1, w2 = g0 - x[ig], g1 - x[ig + 1], g2 - x[ig + 2]
    f0, f1, f2 = a0 - x[ib], a1 - x[ib + 1], a2 - x[ib + 2]
    qw, qx, qy, qz = x[ia], x[ia + 1], x[ia + 2], x[ia + 3]
    hdt = half * dt
    dw, dx_, dy, dz = quat_exp_s(x, w0 * hdt, w1 * hdt, w2 * hdt)
    mw, mx, my, mz = quat_mul_s(qw, qx, qy, qz, dw, dx_, dy, dz)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_rot_s(x, mw, mx, my, mz)
    an0 = r00 * f0 + r01 * f1 + r02 * f2
    an1 = r10 * f0 + r11 * f1 + r12 * f2
    an2 = r20 * f0 + r21 * f1 + r22 * f2 + prm[PRM_GRAVITY]
    v0, v1, v2 = x[iv], x[iv + 1], x[iv + 2]
    _kahan_add(x, iv, c, 4, an0 * dt)
    _kahan_add(x, iv + 1, c, 5, an1 * dt)
    _kahan_add(x, iv + 2, c, 6, an2 * dt)
    _kahan_add(x, ip, c, 7, half * (v0 + x[iv]) * dt)
    _kahan_add(x, ip + 1, c, 8, half * (v1 + x[iv + 1]) * dt)
    _kahan_add(x, ip + 2, c, 9, half * (v2 + x[iv + 2]) * dt)
    # q ⊗ (Exp(ω dt) − 1): Exp(ω dt) − 1 = (cos(θ/2) − 1, ...) with cos − 1 = −2 sin²(θ/4)
    ew, ex, ey, ez = quat_expm1_s(x, w0 * dt, w1 * dt, w2 * dt)
    iw, ix, iy, iz = quat_mul_s(qw, qx, qy, qz, ew, ex, ey, ez)
    _kahan_add(x, ia, c, 0, iw)
    _kahan_add(x, ia + 1, c, 1, ix)
    _kahan_add(x, ia + 2, c, 2, iy)
    _kahan_add(x, ia + 3, c, 3, iz)
    # renormalise only when the norm has drifted: a division every step rounds the direction
    n2 = x[ia] * x[ia] + x[ia + 1] * x[ia + 1] + x[ia + 2] * x[ia + 2] + x[ia + 3] * x[ia + 3]
    if abs(n2 - x.dtype.type(1.0)) > x.dtype.type(4e-7):
        nrm = np.sqrt(n2)
        for k in range(4):
            x[ia + k] /= nrm
            c[k] = x.dtype.type(0.0)


@njit(cache=True, inline="always")
def gap_cov(P, x, lay, prm, w0, w1, w2, f0, f1, f2, dt, Pw):
    """Covariance over an IMU gap bridged with the held last sample (corrected ω, f).

    The unknown deviation of the mean acceleration and rate from the held values over the gap
    (1-σ ``gap_accel_sigma``, ``gap_rate_sigma``) adds var_v += (σ_a dt)², var_p += (σ_a dt²/2)²,
    var_θ += (σ_ω dt)² on top of the ordinary prediction.
    """
    half = x.dtype.type(0.5)
    cov_predict(P, x, lay, prm, w0, w1, w2, f0, f1, f2, dt, Pw)
    sa = prm[PRM_GAP_ACCEL] * dt
    sw = prm[PRM_GAP_RATE] * dt
    sp = half * sa * dt
    ea, ev, ep = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_POS + 1]
    for k in range(3):
        P[ea + k, ea + k] += sw * sw
        P[ev + k, ev + k] += sa * sa
        P[ep + k, ep + k] += sp * sp


# --------------------------------------------------------------------------------------------
# covariance propagation
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def cov_predict(P, x, lay, prm, w0, w1, w2, f0, f1, f2, dt, A):
    """P ← F P Fᵀ + Q_d over Δt = dt with mean corrected rate ω and specific force f (body).

    Two block passes: A = F P for the attitude/velocity/position rows, then P = A Fᵀ for their
    upper triangle, mirrored (F P Fᵀ is symmetric by construction, so this is exact symmetry).
    Rows outside attitude/velocity/position have a diagonal F entry φ (1 for random walks,
    e^{−Δt/τ} for the GNSS Gauss-Markov bias), so their block of P only scales by φ_i φ_j.
    """
    n = P.shape[0]
    one = P.dtype.type(1.0)
    ea, ev, ep = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_POS + 1]
    eg, eb = lay[2 * BLK_BG + 1], lay[2 * BLK_BA + 1]
    en = lay[2 * BLK_GNSSB + 1]
    phi_gm = np.exp(-dt / prm[PRM_GNSS_BIAS_TAU]) if en >= 0 else one
    ia = lay[2 * BLK_ATT]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_rot_s(x, x[ia], x[ia + 1], x[ia + 2], x[ia + 3])
    ew, ex, ey, ez = quat_exp_s(x, w0 * dt, w1 * dt, w2 * dt)
    # F_θθ = R(ω dt)ᵀ, row by row
    t00, t10, t20, t01, t11, t21, t02, t12, t22 = quat_rot_s(x, ew, ex, ey, ez)
    # M = F_vθ = −R [f]× dt, with (R [f]×)[i,:] = [R_i1 f2 − R_i2 f1, R_i2 f0 − R_i0 f2, R_i0 f1 − R_i1 f0]
    m00 = -(r01 * f2 - r02 * f1) * dt
    m01 = -(r02 * f0 - r00 * f2) * dt
    m02 = -(r00 * f1 - r01 * f0) * dt
    m10 = -(r11 * f2 - r12 * f1) * dt
    m11 = -(r12 * f0 - r10 * f2) * dt
    m12 = -(r10 * f1 - r11 * f0) * dt
    m20 = -(r21 * f2 - r22 * f1) * dt
    m21 = -(r22 * f0 - r20 * f2) * dt
    m22 = -(r20 * f1 - r21 * f0) * dt
    # N = F_vba = −R dt
    n00, n01, n02 = -r00 * dt, -r01 * dt, -r02 * dt
    n10, n11, n12 = -r10 * dt, -r11 * dt, -r12 * dt
    n20, n21, n22 = -r20 * dt, -r21 * dt, -r22 * dt

    # Only the nd = 9 rows of attitude, velocity and position have a non-diagonal F; every later
    # row e has F[e,:] = φ_e e_eᵀ. Hence (F P)[e,:] = φ_e P[e,:] needs no work, and in the upper
    # triangle P⁺[i,j] = φ_i φ_j P[i,j] for i ≥ nd. Only A = (F P)[:nd,:] is formed (row views:
    # unit-stride 1-D loops, no two-axis index arithmetic); the columns j ≥ nd of P⁺'s first nd rows
    # are then final, P⁺[i,j] = φ_j A[i,j], and go straight into P (both triangles) in the same pass.
    nd = ep + 3        # att, vel, pos precede every diagonal-F block in every layout (layout.py)
    Pa0, Pa1, Pa2 = P[ea], P[ea + 1], P[ea + 2]
    Pv0, Pv1, Pv2 = P[ev], P[ev + 1], P[ev + 2]
    Pp0, Pp1, Pp2 = P[ep], P[ep + 1], P[ep + 2]
    Pg0, Pg1, Pg2 = P[eg], P[eg + 1], P[eg + 2]
    Pb0, Pb1, Pb2 = P[eb], P[eb + 1], P[eb + 2]
    Aa0, Aa1, Aa2 = A[ea], A[ea + 1], A[ea + 2]
    Av0, Av1, Av2 = A[ev], A[ev + 1], A[ev + 2]
    Ap0, Ap1, Ap2 = A[ep], A[ep + 1], A[ep + 2]

    # ---- A = F P, rows att/vel/pos; columns j ≥ nd of P⁺ written as they are formed ----
    # Writing P[i<nd, j] and P[j, i<nd] at step j is safe: step j is the only one that reads column j
    # of the att/vel/pos rows, and the steps that read columns < nd (j < nd) came first.
    for j in range(n):
        pa0, pa1, pa2 = Pa0[j], Pa1[j], Pa2[j]
        pb0, pb1, pb2 = Pb0[j], Pb1[j], Pb2[j]
        pv0, pv1, pv2 = Pv0[j], Pv1[j], Pv2[j]
        u0 = t00 * pa0 + t01 * pa1 + t02 * pa2 - dt * Pg0[j]
        u1 = t10 * pa0 + t11 * pa1 + t12 * pa2 - dt * Pg1[j]
        u2 = t20 * pa0 + t21 * pa1 + t22 * pa2 - dt * Pg2[j]
        u3 = pv0 + m00 * pa0 + m01 * pa1 + m02 * pa2 + n00 * pb0 + n01 * pb1 + n02 * pb2
        u4 = pv1 + m10 * pa0 + m11 * pa1 + m12 * pa2 + n10 * pb0 + n11 * pb1 + n12 * pb2
        u5 = pv2 + m20 * pa0 + m21 * pa1 + m22 * pa2 + n20 * pb0 + n21 * pb1 + n22 * pb2
        u6 = Pp0[j] + dt * pv0
        u7 = Pp1[j] + dt * pv1
        u8 = Pp2[j] + dt * pv2
        Aa0[j], Aa1[j], Aa2[j] = u0, u1, u2
        Av0[j], Av1[j], Av2[j] = u3, u4, u5
        Ap0[j], Ap1[j], Ap2[j] = u6, u7, u8
        if j >= nd:
            if en >= 0 and j >= en and j < en + 3:
                u0, u1, u2, u3, u4 = phi_gm * u0, phi_gm * u1, phi_gm * u2, phi_gm * u3, phi_gm * u4
                u5, u6, u7, u8 = phi_gm * u5, phi_gm * u6, phi_gm * u7, phi_gm * u8
            Pa0[j], Pa1[j], Pa2[j] = u0, u1, u2
            Pv0[j], Pv1[j], Pv2[j] = u3, u4, u5
            Pp0[j], Pp1[j], Pp2[j] = u6, u7, u8
            Pj = P[j]
            Pj[ea], Pj[ea + 1], Pj[ea + 2] = u0, u1, u2
            Pj[ev], Pj[ev + 1], Pj[ev + 2] = u3, u4, u5
            Pj[ep], Pj[ep + 1], Pj[ep + 2] = u6, u7, u8

    # ---- P⁺ = A Fᵀ, the att/vel/pos block, upper triangle (j ≥ i) ----
    for i in range(nd):
        Ai = A[i]
        Pi = P[i]
        aa0, aa1, aa2 = Ai[ea], Ai[ea + 1], Ai[ea + 2]
        ag0, ag1, ag2 = Ai[eg], Ai[eg + 1], Ai[eg + 2]
        ab0, ab1, ab2 = Ai[eb], Ai[eb + 1], Ai[eb + 2]
        av0, av1, av2 = Ai[ev], Ai[ev + 1], Ai[ev + 2]
        if i <= ea:
            Pi[ea] = aa0 * t00 + aa1 * t01 + aa2 * t02 - dt * ag0
        if i <= ea + 1:
            Pi[ea + 1] = aa0 * t10 + aa1 * t11 + aa2 * t12 - dt * ag1
        if i <= ea + 2:
            Pi[ea + 2] = aa0 * t20 + aa1 * t21 + aa2 * t22 - dt * ag2
        if i <= ev:
            Pi[ev] = av0 + m00 * aa0 + m01 * aa1 + m02 * aa2 + n00 * ab0 + n01 * ab1 + n02 * ab2
        if i <= ev + 1:
            Pi[ev + 1] = av1 + m10 * aa0 + m11 * aa1 + m12 * aa2 + n10 * ab0 + n11 * ab1 + n12 * ab2
        if i <= ev + 2:
            Pi[ev + 2] = av2 + m20 * aa0 + m21 * aa1 + m22 * aa2 + n20 * ab0 + n21 * ab1 + n22 * ab2
        if i <= ep:
            Pi[ep] = Ai[ep] + dt * av0
        if i <= ep + 1:
            Pi[ep + 1] = Ai[ep + 1] + dt * av1
        Pi[ep + 2] = Ai[ep + 2] + dt * av2
    # mirror the block's upper triangle, row by row (unit-stride stores)
    for j in range(1, nd):
        Pj = P[j]
        for i in range(j):
            Pj[i] = P[i, j]
    if en >= 0:
        # the Gauss-Markov rows/columns below the att/vel/pos block: φ_i φ_j
        for i in range(nd, n):
            Pi = P[i]
            for e in range(en, en + 3):
                if i == e:
                    Pi[i] *= phi_gm * phi_gm
                elif i < en or i >= en + 3:
                    Pi[e] *= phi_gm
                    P[e, i] *= phi_gm
                elif i < e:
                    Pi[e] *= phi_gm * phi_gm
                    P[e, i] = Pi[e]

    # ---- + Q_d ----
    qg = prm[PRM_GYRO_NOISE] * prm[PRM_GYRO_NOISE] * dt
    qa = prm[PRM_ACCEL_NOISE] * prm[PRM_ACCEL_NOISE] * dt
    for k in range(3):
        P[ea + k, ea + k] += qg
        P[ev + k, ev + k] += qa
    add_bias_noise(P, lay, prm, dt, phi_gm)


# --------------------------------------------------------------------------------------------
# error injection and reset
# --------------------------------------------------------------------------------------------
# inject (x ← x ⊞ dx, then the reset P ← G P Gᵀ) lives in eskf/iterated_update.py, shared with the
# iterated update; it is imported above.


# --------------------------------------------------------------------------------------------
# one fusion
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def fuse_one(x, P, Pw, prm, lay, st, wk, hcols, kind, t_us, z, r, var_min, var_max, iterated):
    """Build the model for measurement ``kind``, run the shared update, inject on success.

    With ``prm[iterated]`` set, nonlinear models go through the iterated update instead
    (eskf/iterated_update.py: same gate, status record and Joseph form). Scratch: ``wk`` (see _work_views,
    the iterated rows after them), ``hcols`` (second half: the iterated update's) and row 0 of
    ``Pw`` for dx = K y. ``iterated``: None or an int, see WORK_ROWS.
    """
    if kind < MEAS_GNSS_POS or kind > MEAS_MAG:
        return -1
    HP, Kt, Bt, S, G, Hc, R, u, y = _work_views(wk)
    dx = Pw[0]
    if iterated is not None and prm[PRM_ITERATED] > x.dtype.type(0.5) and iekf_applies(kind, prm):
        return iekf_fuse(x, P, prm, lay, st, wk[WORK_ROWS:], hcols, hcols[MAX_HCOLS:], kind, t_us, z, r,
                         prm[PRM_GATE0 + kind], var_min, var_max, HP, Kt, Bt, S, G, Hc, R, u, y, dx)
    return fuse_plain(x, P, prm, lay, st, hcols, kind, t_us, z, r, prm[PRM_GATE0 + kind], var_min, var_max,
                      HP, Kt, Bt, S, G, Hc, R, u, y, dx)


# --------------------------------------------------------------------------------------------
# the per-IMU-sample step: buffer, horizon, fusion, output predictor
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")
def horizon_mean_terms(x, P, lay, prm, f0, f1, f2, dt):
    """Mean terms of the prediction over one covariance interval that the per-sample nominal
    integration leaves out, applied to the horizon state with P from the interval's start:

    * the GNSS Gauss-Markov bias decays in the mean, E[b] ← e^{−Δt/τ} E[b] (the model its Φ uses);
    * with ``prm[second_order]`` set, the second-order means of eskf/second_order.py: Δv (the 1 − cos
      and δθ × δb_a terms) and the attitude drift −½ E[δθ × δb_g] Δt.

    ``f`` is the interval's mean bias-corrected specific force (body), ``dt`` its length (s).
    """
    ign = lay[2 * BLK_GNSSB]
    if ign >= 0:
        k = np.exp(-dt / prm[PRM_GNSS_BIAS_TAU])
        for i in range(3):
            x[ign + i] *= k
    if prm[PRM_SECOND_ORDER] > x.dtype.type(0.5):
        dv0, dv1, dv2, p0, p1, p2 = second_order_means(x, P, lay, f0, f1, f2, dt)
        iv, ia = lay[2 * BLK_VEL], lay[2 * BLK_ATT]
        c = x[lay[2 * BLK_COMP]:]
        _kahan_add(x, iv, c, 4, dv0)
        _kahan_add(x, iv + 1, c, 5, dv1)
        _kahan_add(x, iv + 2, c, 6, dv2)
        qw, qx, qy, qz = x[ia], x[ia + 1], x[ia + 2], x[ia + 3]
        ew, ex, ey, ez = quat_expm1_s(x, p0, p1, p2)
        iw, ix, iy, iz = quat_mul_s(qw, qx, qy, qz, ew, ex, ey, ez)
        _kahan_add(x, ia, c, 0, iw)
        _kahan_add(x, ia + 1, c, 1, ix)
        _kahan_add(x, ia + 2, c, 2, iy)
        _kahan_add(x, ia + 3, c, 3, iz)


@njit(cache=True)
def _flush_cov(x, P, Pw, lay, prm, iv, acc):
    """Covariance prediction over the IMU samples accumulated since the last one."""
    cnt = iv[IV_COV_N]
    if cnt == 0:
        return
    dt = acc[6]
    inv = x.dtype.type(1.0) / x.dtype.type(cnt)
    horizon_mean_terms(x, P, lay, prm, acc[3] * inv, acc[4] * inv, acc[5] * inv, dt)
    cov_predict(P, x, lay, prm, acc[0] * inv, acc[1] * inv, acc[2] * inv,
                acc[3] * inv, acc[4] * inv, acc[5] * inv, dt, Pw)
    for k in range(ACC_LEN):
        acc[k] = x.dtype.type(0.0)
    iv[IV_COV_N] = 0
    iv[IV_N_COVP] += 1


@njit(cache=True)
def _repropagate(x, xo, lay, prm, iv, imu_t, imu_d):
    """The exact output predictor: xo ← x propagated through every buffered IMU sample after the
    horizon (the engine's hz_replay gives the rows and intervals)."""
    for k in range(x.shape[0]):
        xo[k] = x[k]
    for k in range(iv[IV_COUNT]):
        s, dt_us = hz_replay(iv, imu_t, k)
        nominal_step(xo, lay, prm, imu_d[s, 0], imu_d[s, 1], imu_d[s, 2],
                     imu_d[s, 3], imu_d[s, 4], imu_d[s, 5], _dt_s(x, dt_us))


@njit(cache=True)
def _fuse_controlled(x, P, Pw, prm, lay, iv, st, att, ah, wk, hcols, kind, t_us, z, r, var_min, var_max,
                     iterated):
    """``fuse_one`` under the aiding control of eskf/aid_control.py: the magnetometer in its current
    mode, and the continue / reset / fallback decision after a GNSS or magnetometer attempt. The
    attempt's status record goes to the attempt ring (att, ah; core/attempts.py)."""
    HP, Kt, Bt, S, G, Hc, R, u, y = _work_views(wk)
    if kind == MEAS_MAG and iv[IV_MAG_MODE] != 0:
        code = mag_fallback_fuse(x, P, prm, lay, st, iv, hcols, t_us, z, r, prm[PRM_GATE0 + kind], var_min,
                                 var_max, HP, Kt, Bt, S, G, Hc, R, u, y, Pw[0])
        if code != -1:
            attempt_capture(att, ah, st)
            return code
    code = fuse_one(x, P, Pw, prm, lay, st, wk, hcols, kind, t_us, z, r, var_min, var_max, iterated)
    attempt_capture(att, ah, st)
    if is_gnss(kind):
        gnss_control(x, P, prm, lay, iv, kind, t_us, z, r, code, y, Hc, hcols, R)
    elif kind == MEAS_MAG:
        mag_control(iv, kind, t_us, code)
    return code


@njit(cache=True, inline="always")   # compiled inside eskf_imu (and eskf_run_batch): one level fewer
def eskf_step(x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r,
              st, att, ah, wk, hcols, var_min, var_max, imu_f, t_us, g0, g1, g2, a0, a1, a2, iterated):
    """Accept one IMU sample (sample time t_us, gyro rad/s, accel m/s², body FRD).

    The driver of the horizon engine (core/horizon.py, gaps split at every queued measurement):
    the engine buffers the sample and says what is due, this function does the arithmetic.
    Returns the number of fusions attempted at the horizon (≥ 0), or −1 if the sample was
    rejected (non-finite, out of range or dt ≤ 0; counted, nothing else changes).
    """
    # inputs arrive as host floats: cast once to the filter dtype (a conversion, no arithmetic)
    T = x.dtype.type
    code, t_prev_out, g0, g1, g2, a0, a1, a2 = hz_accept(iv, prm, imu_t, imu_f, imu_d, t_us,
                                                         T(g0), T(g1), T(g2), T(a0), T(a1), T(a2))
    if code <= 0:
        return code

    ig, ib = lay[2 * BLK_BG], lay[2 * BLK_BA]
    prm[PRM_GYRO_MEAS_X] = g0
    prm[PRM_GYRO_MEAS_X + 1] = g1
    prm[PRM_GYRO_MEAS_X + 2] = g2
    # output predictor: advance the current-time state by this sample (the held one across a gap)
    nominal_step(xo, lay, prm, g0, g1, g2, a0, a1, a2, _dt_s(x, t_us - t_prev_out))

    # advance the delayed horizon: the engine says what is due, in order
    nfused = 0
    while True:
        ev, s, t_a, t_b = hz_next(iv, imu_t, imu_f, mq_t, mq_k, 1)
        if ev == HZ_DONE:
            break
        if ev == HZ_FUSE:
            _flush_cov(x, P, Pw, lay, prm, iv, acc)
            _fuse_controlled(x, P, Pw, prm, lay, iv, st, att, ah, wk, hcols, mq_k[s], mq_t[s], mq_z[s], mq_r[s],
                             var_min, var_max, iterated)
            hz_fused(iv, mq_t, mq_k, s)
            nfused += 1
        elif ev == HZ_FLUSH:
            _flush_cov(x, P, Pw, lay, prm, iv, acc)
        else:
            # the buffered sample (rates h, specific force k) that the horizon integrates next
            h0, h1, h2 = imu_d[s, 0], imu_d[s, 1], imu_d[s, 2]
            k0, k1, k2 = imu_d[s, 3], imu_d[s, 4], imu_d[s, 5]
            dt = _dt_s(x, t_b - t_a)
            nominal_step(x, lay, prm, h0, h1, h2, k0, k1, k2, dt)
            if ev == HZ_SAMPLE:
                acc[0] += h0 - x[ig]
                acc[1] += h1 - x[ig + 1]
                acc[2] += h2 - x[ig + 2]
                acc[3] += k0 - x[ib]
                acc[4] += k1 - x[ib + 1]
                acc[5] += k2 - x[ib + 2]
                acc[6] += dt
                iv[IV_COV_N] += 1
                if iv[IV_COV_N] >= iv[IV_DECIM]:
                    _flush_cov(x, P, Pw, lay, prm, iv, acc)
            else:
                # a piece of a gap, bridged with the held sample (HZ_GAP)
                gap_cov(P, x, lay, prm, h0 - x[ig], h1 - x[ig + 1], h2 - x[ig + 2],
                        k0 - x[ib], k1 - x[ib + 1], k2 - x[ib + 2], dt, Pw)
    if nfused > 0:
        _repropagate(x, xo, lay, prm, iv, imu_t, imu_d)
    return nfused


@njit(cache=True, inline="always")   # under eskf_push: one compiled level fewer
def eskf_push_meas(iv, mq_t, mq_k, mq_z, mq_r, kind, t_us, z, r, m):
    """Queue a measurement with its sample time. Returns 0, or a negative reject code."""
    return hz_push(iv, mq_t, mq_k, mq_z, mq_r, kind, t_us, z, r, m, 5)


@njit(cache=True, inline="always")   # under eskf_start_packed: one compiled level fewer
def eskf_start(x, xo, P, prm, lay, iv, imu_t, imu_d, mq_t, mq_k, t_us):
    """Mark the filter initialised with its state valid at sample time t_us (the horizon).

    Buffered IMU samples at or before t_us are dropped; the output state is propagated through
    the rest.
    """
    hz_start(iv, imu_t, mq_t, mq_k, t_us)
    aid_start(iv, t_us)
    _repropagate(x, xo, lay, prm, iv, imu_t, imu_d)


# --------------------------------------------------------------------------------------------
# direct entry points (benchmarks, tests, replay): no horizon, no queue
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def eskf_predict(x, P, Pw, prm, lay, g0, g1, g2, a0, a1, a2, dt):
    """One full predict: nominal integration and covariance propagation over dt (s)."""
    T = x.dtype.type
    g0, g1, g2, a0, a1, a2, dt = T(g0), T(g1), T(g2), T(a0), T(a1), T(a2), T(dt)
    ig, ib = lay[2 * BLK_BG], lay[2 * BLK_BA]
    w0, w1, w2 = g0 - x[ig], g1 - x[ig + 1], g2 - x[ig + 2]
    f0, f1, f2 = a0 - x[ib], a1 - x[ib + 1], a2 - x[ib + 2]
    nominal_step(x, lay, prm, g0, g1, g2, a0, a1, a2, dt)
    horizon_mean_terms(x, P, lay, prm, f0, f1, f2, dt)
    cov_predict(P, x, lay, prm, w0, w1, w2, f0, f1, f2, dt, Pw)


@njit(cache=True)
def eskf_predict_batch(x, P, Pw, prm, lay, imu, dt):
    """``imu.shape[0]`` predicts inside one compiled call; imu rows are [gyro(3), accel(3)]."""
    for k in range(imu.shape[0]):
        eskf_predict(x, P, Pw, prm, lay, imu[k, 0], imu[k, 1], imu[k, 2], imu[k, 3], imu[k, 4], imu[k, 5], dt)


@njit(cache=True)
def eskf_fuse_now(x, P, Pw, prm, lay, st, att, ah, wk, hcols, var_min, var_max, kind, t_us, z, r, iterated):
    """Fuse one measurement into (x, P) immediately (no delay handling). Returns the FUSE_* code;
    the attempt goes to the attempt ring (att, ah)."""
    code = fuse_one(x, P, Pw, prm, lay, st, wk, hcols, kind, t_us, z, r, var_min, var_max, iterated)
    attempt_capture(att, ah, st)
    return code


@njit(cache=True)
def eskf_run_batch(x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r,
                   st, att, ah, wk, hcols, var_min, var_max, imu_f, t_imu, imu, m_at, m_kind, m_t, m_z, m_r, m_dim,
                   iterated):
    """Run len(t_imu) IMU steps in one compiled call (replay, benchmarks, allocation tests).

    Measurement j is queued just before IMU step ``m_at[j]`` (its arrival), with sample time
    ``m_t[j]``; ``m_at`` must be non-decreasing. Returns the number of fusions attempted.
    """
    j = 0
    nm = m_at.shape[0]
    total = 0
    for k in range(t_imu.shape[0]):
        while j < nm and m_at[j] <= k:
            eskf_push_meas(iv, mq_t, mq_k, mq_z, mq_r, m_kind[j], m_t[j], m_z[j], m_r[j], m_dim[j])
            j += 1
        r = eskf_step(x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r,
                      st, att, ah, wk, hcols, var_min, var_max, imu_f, t_imu[k],
                      imu[k, 0], imu[k, 1], imu[k, 2], imu[k, 3], imu[k, 4], imu[k, 5], iterated)
        if r > 0:
            total += r
    return total


# --------------------------------------------------------------------------------------------
# packed entry points: what the Python class and the benchmark call
# --------------------------------------------------------------------------------------------
# Every kernel array is a view of one float buffer ``fb`` and one int64 buffer ``ib`` (slots from
# layout.ESKF_PACK): a 19-array signature costs 3-4 µs of argument unboxing per call from Python,
# two arrays ~0.5 µs. The entry points are compiled with ``_nrt=False``: the buffers then carry no
# NRT meminfo, so the views carved per call cost no atomic reference counting.
_S = ESKF_PACK.slot
S_X, S_XO, S_PRM, S_ACC, S_VMIN, S_VMAX = (_S[k] for k in ("x", "xo", "prm", "acc", "var_min", "var_max"))
S_P, S_PW, S_IMUD, S_MQZ, S_MQR, S_WK = (_S[k] for k in ("P", "Pw", "imu_d", "mq_z", "mq_r", "wk"))
S_LAY, S_IV, S_IMUT, S_MQT, S_MQK, S_HC, S_ST = (_S[k] for k in ("lay", "iv", "imu_t", "mq_t", "mq_k", "hcols",
                                                                 "status"))
S_IMUF, S_ATT, S_AH = _S["imu_f"], _S["attempts"], _S["attempt_head"]


@njit(cache=True)
def unpack(fb, ib):
    """Every kernel array as a view of the packed buffers, in ``eskf_step``'s argument order."""
    x = fvec(fb, ib, S_X)
    return (x, fvec(fb, ib, S_XO), fmat(fb, ib, S_P), fmat(fb, ib, S_PW), fvec(fb, ib, S_PRM), ivec(ib, S_LAY),
            ivec(ib, S_IV), fvec(fb, ib, S_ACC), ivec(ib, S_IMUT), fmat(fb, ib, S_IMUD), ivec(ib, S_MQT),
            ivec(ib, S_MQK), fmat(fb, ib, S_MQZ), fmat(fb, ib, S_MQR), status_view(ivec(ib, S_ST), x),
            attempt_view(ivec(ib, S_ATT), x), ivec(ib, S_AH), fmat(fb, ib, S_WK), ivec(ib, S_HC), fvec(fb, ib, S_VMIN),
            fvec(fb, ib, S_VMAX), ivec(ib, S_IMUF))


@njit(cache=True, _nrt=False, inline="always")   # views only: one compiled level fewer
def _unpack_nonrt(fb, ib):
    """``unpack`` with the intrinsic views: for the ``_nrt=False`` entry points only."""
    x = fvec_nonrt(fb, ib, S_X)
    return (x, fvec_nonrt(fb, ib, S_XO), fmat_nonrt(fb, ib, S_P), fmat_nonrt(fb, ib, S_PW), fvec_nonrt(fb, ib, S_PRM),
            ivec_nonrt(ib, S_LAY), ivec_nonrt(ib, S_IV), fvec_nonrt(fb, ib, S_ACC), ivec_nonrt(ib, S_IMUT),
            fmat_nonrt(fb, ib, S_IMUD), ivec_nonrt(ib, S_MQT), ivec_nonrt(ib, S_MQK), fmat_nonrt(fb, ib, S_MQZ),
            fmat_nonrt(fb, ib, S_MQR), status_view(ivec_nonrt(ib, S_ST), x),
            attempt_view(ivec_nonrt(ib, S_ATT), x), ivec_nonrt(ib, S_AH), fmat_nonrt(fb, ib, S_WK),
            ivec_nonrt(ib, S_HC), fvec_nonrt(fb, ib, S_VMIN), fvec_nonrt(fb, ib, S_VMAX), ivec_nonrt(ib, S_IMUF))


@njit(cache=True, _nrt=False)
def eskf_imu(fb, ib, t_us, gyro, accel, iterated):
    """``eskf_step`` on the packed buffers: one IMU sample (µs; gyro rad/s, accel m/s², body FRD,
    3-vectors of any float dtype, cast to the filter dtype inside)."""
    x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r, st, att, ah, wk, hcols, vmin, vmax, \
        imu_f = _unpack_nonrt(fb, ib)
    return eskf_step(x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r, st, att, ah, wk, hcols,
                     vmin, vmax, imu_f, t_us, gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2], iterated)


_fv, _fm, _iv = fvec_nonrt, fmat_nonrt, ivec_nonrt     # short names for the entry points below


@njit(cache=True, _nrt=False)
def eskf_push(fb, ib, kind, t_us, z, r, m):
    """``eskf_push_meas`` on the packed buffers (z, r: the first m values and variances)."""
    return eskf_push_meas(_iv(ib, S_IV), _iv(ib, S_MQT), _iv(ib, S_MQK), _fm(fb, ib, S_MQZ), _fm(fb, ib, S_MQR),
                          kind, t_us, z, r, m)


@njit(cache=True, _nrt=False)
def eskf_start_packed(fb, ib, t_us):
    """``eskf_start`` on the packed buffers."""
    eskf_start(_fv(fb, ib, S_X), _fv(fb, ib, S_XO), _fm(fb, ib, S_P), _fv(fb, ib, S_PRM), _iv(ib, S_LAY),
               _iv(ib, S_IV), _iv(ib, S_IMUT), _fm(fb, ib, S_IMUD), _iv(ib, S_MQT), _iv(ib, S_MQK), t_us)


@njit(cache=True, _nrt=False)
def eskf_predict_packed(fb, ib, gyro, accel, dt):
    """``eskf_predict`` (nominal + full covariance over dt s, no horizon) on the packed buffers."""
    eskf_predict(_fv(fb, ib, S_X), _fm(fb, ib, S_P), _fm(fb, ib, S_PW), _fv(fb, ib, S_PRM), _iv(ib, S_LAY),
                 gyro[0], gyro[1], gyro[2], accel[0], accel[1], accel[2], dt)


@njit(cache=True, _nrt=False)
def eskf_predict_batch_packed(fb, ib, imu, dt):
    """``eskf_predict_batch`` on the packed buffers."""
    eskf_predict_batch(_fv(fb, ib, S_X), _fm(fb, ib, S_P), _fm(fb, ib, S_PW), _fv(fb, ib, S_PRM),
                       _iv(ib, S_LAY), imu, dt)


@njit(cache=True, _nrt=False)
def eskf_fuse_packed(fb, ib, kind, t_us, z, r, iterated):
    """``eskf_fuse_now`` on the packed buffers: fused at once, no delay handling. z, r: the
    measurement's values and variances in the filter dtype (length ≥ its dimension)."""
    x = _fv(fb, ib, S_X)
    return eskf_fuse_now(x, _fm(fb, ib, S_P), _fm(fb, ib, S_PW), _fv(fb, ib, S_PRM), _iv(ib, S_LAY),
                         status_view(_iv(ib, S_ST), x), attempt_view(_iv(ib, S_ATT), x), _iv(ib, S_AH),
                         _fm(fb, ib, S_WK), _iv(ib, S_HC), _fv(fb, ib, S_VMIN), _fv(fb, ib, S_VMAX), kind, t_us, z, r,
                         iterated)


@njit(cache=True, _nrt=False)
def eskf_run_batch_packed(fb, ib, t_imu, imu, m_at, m_kind, m_t, m_z, m_r, m_dim, iterated):
    """``eskf_run_batch`` on the packed buffers."""
    x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r, st, att, ah, wk, hcols, vmin, vmax, \
        imu_f = _unpack_nonrt(fb, ib)
    return eskf_run_batch(x, xo, P, Pw, prm, lay, iv, acc, imu_t, imu_d, mq_t, mq_k, mq_z, mq_r, st, att, ah, wk, hcols,
                          vmin, vmax, imu_f, t_imu, imu, m_at, m_kind, m_t, m_z, m_r, m_dim, iterated)
