"""InEKF kernels: right-invariant error on SE₂(3), X = Exp(ξ) X̂, left-multiplied update X⁺ = Exp(δ) X̂.

The "imperfect" InEKF (Hartley et al., IJRR 2020): X = (R_nb, v_ned, p_ned) ∈ SE₂(3) carries the
invariant error; the IMU biases and the extra states (hard iron b_mag in body FRD, baro bias,
GNSS Gauss-Markov position bias in NED) are additive, b = b̂ + δb. Numba, dtype-generic.

Error state (order from the layout, see inekf.py): ξ = (φ, ρ_v, ρ_p) then δb_g, δb_a, δb_mag,
δb_baro, δb_gnss. To first order φ = R̂ δθ_body is the attitude error in NED, and
ρ_v = δv + [v̂]× φ, ρ_p = δp + [p̂ − o]× φ.

**Local origin o.** ρ_p is taken about a local origin o (stored with the state, ``acc[7:10]``), not
the home: the error of X_o = T_o X with T_o = (I, 0, −o). A translation is a symmetry of the IMU
dynamics, so the error in that frame is exactly ξ_o = Ad_{T_o} ξ and all the invariant-filter
properties hold unchanged. o is moved to the horizon position at every covariance step; moving it
by d maps the error exactly by ρ_p ← ρ_p − [d]× φ, which is folded into Φ at no cost. This keeps
the filter independent of the distance from home and keeps P well conditioned in float32 (about
home, ρ_p at 30 km would carry [p̂]× φ ≈ 100 m of correlated error for a 1 m position error).

**Error dynamics** (ω = ω_m − b̂_g, f = f_m − b̂_a, G = [g_n]×, p̂ relative to o)::

    ξ̇ = A ξ + B δb − Ad_X̂ (n_g, n_a, 0),     A = [[0, 0, 0], [G, 0, 0], [0, I, 0]]   (state-free)
    B_φ = [−R̂, 0],  B_v = [−[v̂]× R̂, −R̂],  B_p = [−[p̂]× R̂, 0]            (columns δb_g, δb_a)
    δḃ_g = n_bg, δḃ_a = n_ba, δḃ_mag = n_m, δḃ_baro = n_b, δḃ_gnss = −δb_gnss/τ + n_gm

The bias-free dynamics are group affine, so the SE₂(3) block of Φ is exactly
Φ_ξξ = exp(AΔt) = [[I, 0, 0], [GΔt, I, 0], [½GΔt², IΔt, I]] (A³ = 0) and does not depend on the
estimate. The bias columns are integrated exactly for B held at the mid-interval state,
Φ_ξb = (IΔt + AΔt²/2 + A²Δt³/6) B. Q_d = Ad_X̂ diag(σ_g², σ_a², 0) Ad_X̂ᵀ Δt (white noise,
Q_d = Q_c·Δt), bias noise and the GM term as in the ESKF. P ← Φ P Φᵀ + Q_d is evaluated by
blocks (9 ξ rows against the n columns, then the 9×9 block); the bias block only scales by the GM
factor. Covariance prediction is decimated (every ``cov_decim`` IMU samples, default 10).

**Measurements** (one shared ``kalman_update``: Joseph form, Cholesky, gates, floors, NaN guards).
A left-invariant observation y = X b (Barrau & Bonnabel) gives, for the *left*-invariant error
ξ_L (X = X̂ Exp(ξ_L)), the state-free Jacobian H_L of X̂⁻¹ y − b ≈ ξ_L^ b. GNSS position
(b = (l_b, 0, 1): y = p + R l_b), GNSS velocity (b = (ω × l_b, 1, 0): y = v + R(ω × l_b)) and the
baro (a row of y = p) are left-invariant. We form their update **by the adjoint mapping**
ξ_L = Ad_{X̂⁻¹} ξ, i.e. H = R̂ H_L Ad_{X̂⁻¹}, with the innovation kept in NED, z − h(X̂)::

    GNSS pos:  H_φ = −[p̂ − o + R̂ l]×,  H_ρp = I,  H_bgnss = I
    GNSS vel:  H_φ = −[v̂ + R̂ (ω × l)]×, H_ρv = I,  H_bg = R̂ [l]×
    baro:      h = −p_d + b_baro:  H_φ = [−(p̂ − o)_E, (p̂ − o)_N, 0],  H_ρp,d = −1,  H_bbaro = 1
The alternative, a left-invariant formulation (P_L = Ad_{X̂⁻¹} P Ad_{X̂⁻¹}ᵀ, update, map back),
is the same linear Kalman step (a measurement multiplied by the invertible R̂ᵀ gives the same K y
and P⁺), but costs two n×n adjoint transforms per fix, needs a second injection rule, and turns
the NED-diagonal GNSS noise diag(σ_h², σ_h², σ_v²) into the full R̂ᵀ N R̂ that our shared update
(diagonal R) cannot take. The additive GNSS bias (NED) also enters the NED innovation linearly.

The magnetometer y = Rᵀ m_n + b_mag = X⁻¹ (m_n, 0, 0) + b_mag is a body-frame measurement of a
known world vector (in Barrau & Bonnabel's terms the *right*-invariant observation type, the one
matched to this error). Its update is written in invariant form::

    z_inv = R̂ (y − b̂_mag) − m_n ≈ [m_n]× φ + R̂ δb_mag + R̂ n,   H_φ = [m_n]× (constant), H_bmag = R̂
with noise R̂ N R̂ᵀ = σ² I for the isotropic noise the firmware gives. For unequal per-axis
variances the same update is done in the body frame (rows multiplied by R̂ᵀ: z − h, R̂ᵀ[m_n]×, I),
which is exact with diagonal N.

**Injection and reset.** X̂⁺ = Exp(δ) X̂ (q⁺ = Exp(φ) ⊗ q̂, v⁺ = Exp(φ) v̂ + J_l(φ) ρ_v,
p⁺ − o = Exp(φ)(p̂ − o) + J_l(φ) ρ_p), b⁺ = b̂ + δb. The error about the new estimate is
ξ' = Log(Exp(ξ) Exp(−δ)) ≈ J_l(δ)(ξ − δ), so the reset Jacobian is G = J_l(δ) ≈ I + ½ ad_δ on
the ξ block (ad_δ = [[φ×, 0, 0], [ρ_v×, φ×, 0], [ρ_p×, 0, φ×]]) and P ← G P Gᵀ.

**Delayed fusion** is core/horizon.py's engine (PX4 EKF2's horizon), driven by ``inekf_step`` /
``_horizon_advance`` / ``inekf_resume``: ``x, P`` live ``delay_us`` behind the newest IMU sample;
IMU samples wait in the engine's ring; measurements wait in its queue with their own sample time
and are fused when the horizon reaches it; the published ``xo`` is ``x`` propagated exactly
through the buffered samples after a fusion, else advanced one sample. A sample with dt ≤ 0 is
dropped; one after a jump > max_dt is not integrated: the interval is bridged with the held
previous sample as one step (``split_gaps`` = 0: measurements inside it are fused at its end) and
P gets the ESKF's manoeuvre noise over it (gap_accel/rate_sigma, mapped by Ad_X̂), so a timestamp
jump is survivable. Both are counted (n_bad_dt). The nominal integrator is this module's own:
exact on SE₂(3) for an IMU sample held over its interval (R Exp(ωΔt), Γ₁/Γ₂ for v and p), with
Kahan-compensated position like the ESKF's.

**Packed buffers.** numba's dispatcher costs ≈ 70 ns per argument (measured here: 25 arguments
≈ 2.1 µs of pure call overhead, the whole InEKF predict budget), so the kernel state lives in two
flat preallocated arrays laid out by ``layout.INEKF_PACK`` (the PackPlan every filter uses):
``fb`` (filter dtype: x, xo, compensations, accumulators, prm, floors, P, work, IMU ring rows,
measurement queue rows) and ``ib`` (int64: the plan's header, lay, iv, ring times and gap flags,
queue times and tags). The status record is a separate argument of ``inekf_resume`` only. The
Python class holds the plan's named numpy views into the same memory.
"""

import numpy as np
from numba import njit

from estimator.core.attempts import AH_LEN, ATTEMPT_RING_LEN, attempt_capture, attempt_view, attempt_words
from estimator.core.horizon import (
    HZ_DONE,
    HZ_FUSE,
    HZ_GAP,
    hz_accept,
    hz_due,
    hz_fused,
    hz_next,
    hz_pending,
    hz_push,
    hz_replay,
    hz_start,
)
from estimator.core.kernel_common import (
    add_bias_noise,
    add_block,
    fmat,
    fmat_nonrt,
    fvec,
    fvec_nonrt,
    ivec,
    ivec_nonrt,
    view2,
)
from estimator.core.layout import (
    BLK_ATT,
    BLK_BA,
    BLK_BAROB,
    BLK_BG,
    BLK_GNSSB,
    BLK_MAGB,
    BLK_POS,
    BLK_VEL,
    BLOCK_SLOTS,
    INEKF_PACK,
)
from estimator.core.params import (
    IV_COUNT,
    IV_COV_N,
    IV_DECIM,
    IV_MQ_MIN,
    IV_N_COVP,
    IV_T_HOR,
    N_INTS,
    N_PARAMS,
    PRM_ACCEL_NOISE,
    PRM_GAP_ACCEL,
    PRM_GAP_RATE,
    PRM_GATE0,
    PRM_GNSS_BIAS_TAU,
    PRM_GRAVITY,
    PRM_GYRO_LIMIT,
    PRM_GYRO_MEAS_X,
    PRM_GYRO_NOISE,
    PRM_LEVER_X,
    PRM_MAG_N,
)
from estimator.core.se23 import so3_left_jacobian
from estimator.core.so3 import quat_exp, quat_exp_s, quat_mul, quat_mul_s, quat_normalise, quat_rot_s, quat_to_rot
from estimator.core.status import MAX_MEAS_DIM, MEAS_BARO, MEAS_GNSS_POS, MEAS_GNSS_VEL, MEAS_MAG
from estimator.core.update import kalman_update

MAX_HCOLS = 12
ADDITIVE = (BLK_BG, BLK_BA, BLK_MAGB, BLK_BAROB, BLK_GNSSB)   # blocks with b = b̂ + δb
ACC_LEN = 10          # Σω (3), Σf (3), Σdt (1), local origin o (3)
ACC_ORG = 7
N_COMP = 6            # Kahan compensation of v (3) and p (3), one set for x and one for xo
N_LAY = 2 * len(BLOCK_SLOTS)

# ---- packed buffers: layout.INEKF_PACK (slots generated from its name tuples, never hand-numbered) ----
_S = INEKF_PACK.slot
S_X, S_XO, S_XC, S_XOC, S_ACC, S_PRM = (_S[k] for k in ("x", "xo", "xc", "xoc", "acc", "prm"))
S_VMIN, S_VMAX, S_P, S_WK, S_IMUD, S_MQZ, S_MQR = (_S[k] for k in ("var_min", "var_max", "P", "wk", "imu_d", "mq_z",
                                                                   "mq_r"))
S_LAY, S_IV, S_IMUT, S_IMUF, S_MQT, S_MQK, S_HC = (_S[k] for k in ("lay", "iv", "imu_t", "imu_f", "mq_t", "mq_k",
                                                                   "hcols"))
S_ATT, S_AH = _S["attempts"], _S["attempt_head"]


@njit(cache=True)
def frozen_constants():
    """The imported slot numbers this module was compiled with (numba freezes globals)."""
    return (N_PARAMS, N_INTS, N_LAY, PRM_GYRO_MEAS_X, PRM_GYRO_LIMIT, PRM_GAP_RATE, PRM_GRAVITY, IV_MQ_MIN,
            IV_T_HOR, BLK_GNSSB, MEAS_MAG, MAX_MEAS_DIM)


def live_constants() -> tuple:
    return (N_PARAMS, N_INTS, N_LAY, PRM_GYRO_MEAS_X, PRM_GYRO_LIMIT, PRM_GAP_RATE, PRM_GRAVITY, IV_MQ_MIN,
            IV_T_HOR, BLK_GNSSB, MEAS_MAG, MAX_MEAS_DIM)


_CACHE_CHECKED = False


def ensure_cache_fresh() -> bool:
    """Guard against a stale numba cache: it is keyed on this file's timestamp only, so after an
    edit of params.py / layout.py / status.py the cached kernels would keep the old slot numbers.
    If they differ from the live ones, every kernel of this module is flushed from the cache and
    recompiled. Returns True if a flush was needed. Checked once per process."""
    global _CACHE_CHECKED
    if _CACHE_CHECKED:
        return False
    _CACHE_CHECKED = True
    if tuple(frozen_constants()) == live_constants():
        return False
    import warnings

    from numba.core.registry import CPUDispatcher
    for obj in list(globals().values()):
        if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == __name__:
            cache = getattr(obj, "_cache", None)
            if cache is not None:
                cache.flush()
            if obj.overloads:
                obj.recompile()
    warnings.warn("inekf.kernels: stale numba cache (slot numbers changed); recompiled", stacklevel=2)
    return True


def work_size(n: int) -> int:
    """Length of the float scratch buffer for an n-state filter (see ``_work``)."""
    # S, G, HP, Kt, Bt, u, y, Hc, dx, R, q1, q2, J, tmp, Tr, C, M
    return (36 + 36 + 6 * n + 6 * n + 6 * n + 6 + 6 + MAX_MEAS_DIM * MAX_HCOLS + n + 9 + 4 + 4 + 9 + 9
            + 9 * n + 27 + 9)



def buffer_shapes(nx: int, n: int, n_imu: int, n_meas: int, dtype) -> dict[str, tuple[int, ...]]:
    """The shapes of the packed arrays (layout.INEKF_PACK.allocate takes them); ``dtype`` the float
    dtype (the attempt ring's records hold floats of it)."""
    return {"x": (nx,), "xo": (nx,), "xc": (N_COMP,), "xoc": (N_COMP,), "acc": (ACC_LEN,), "prm": (N_PARAMS,),
            "var_min": (n,), "var_max": (n,), "P": (n, n), "wk": (work_size(n),), "imu_d": (n_imu, 6),
            "mq_z": (n_meas, MAX_MEAS_DIM), "mq_r": (n_meas, MAX_MEAS_DIM), "lay": (N_LAY,), "iv": (N_INTS,),
            "imu_t": (n_imu,), "imu_f": (n_imu,), "mq_t": (n_meas,), "mq_k": (n_meas,), "hcols": (MAX_HCOLS,),
            "attempts": (attempt_words(ATTEMPT_RING_LEN, dtype),), "attempt_head": (AH_LEN,)}


@njit(cache=True)
def _views(fb, ib):
    """Named views into the packed buffers (no allocation)."""
    return (fvec(fb, ib, S_X), fvec(fb, ib, S_XO), fvec(fb, ib, S_ACC), fvec(fb, ib, S_PRM), fvec(fb, ib, S_VMIN),
            fvec(fb, ib, S_VMAX), fmat(fb, ib, S_P), fvec(fb, ib, S_WK), fmat(fb, ib, S_IMUD), fmat(fb, ib, S_MQZ),
            fmat(fb, ib, S_MQR), ivec(ib, S_LAY), ivec(ib, S_IV), ivec(ib, S_IMUT), ivec(ib, S_MQT), ivec(ib, S_MQK),
            ivec(ib, S_HC))


@njit(cache=True)
def _work(wk, n):
    """Carve the scratch buffer into named arrays (views, no allocation; fusion/covariance paths only)."""
    o1 = 36
    o2 = o1 + 36
    o3 = o2 + 6 * n
    o4 = o3 + 6 * n
    o5 = o4 + 6 * n
    o6 = o5 + 6
    o7 = o6 + 6
    o8 = o7 + MAX_MEAS_DIM * MAX_HCOLS
    o9 = o8 + n
    o10 = o9 + 9
    o11 = o10 + 4
    o12 = o11 + 4
    o13 = o12 + 9
    o14 = o13 + 9
    o15 = o14 + 9 * n
    o16 = o15 + 27
    S = view2(wk, 0, 6, 6)
    G = view2(wk, o1, 6, 6)
    HP = view2(wk, o2, 6, n)
    Kt = view2(wk, o3, 6, n)
    Bt = view2(wk, o4, 6, n)
    u = wk[o5:o6]
    y = wk[o6:o7]
    Hc = view2(wk, o7, MAX_MEAS_DIM, MAX_HCOLS)
    dx = wk[o8:o9]
    R = view2(wk, o9, 3, 3)
    q1 = wk[o10:o11]
    q2 = wk[o11:o12]
    J = view2(wk, o12, 3, 3)
    tmp = wk[o13:o14]
    Tr = view2(wk, o14, 9, n)
    C = wk[o15:o16].reshape((3, 3, 3))
    M = view2(wk, o16, 3, 3)
    return S, G, HP, Kt, Bt, u, y, Hc, dx, R, q1, q2, J, tmp, Tr, C, M


@njit(cache=True)
def _cov_work(wk, n):
    """Only the scratch the covariance path needs (R, q1, q2, Tr, C, M), same offsets as ``_work``."""
    o9 = 36 + 36 + 18 * n + 12 + MAX_MEAS_DIM * MAX_HCOLS + n
    o14 = o9 + 9 + 4 + 4 + 9 + 9
    o15 = o14 + 9 * n
    o16 = o15 + 27
    R = view2(wk, o9, 3, 3)
    q1 = wk[o9 + 9:o9 + 13]
    q2 = wk[o9 + 13:o9 + 17]
    Tr = view2(wk, o14, 9, n)
    C = wk[o15:o16].reshape((3, 3, 3))
    M = view2(wk, o16, 3, 3)
    return R, q1, q2, Tr, C, M


# --------------------------------------------------------------------------------------------
# continuous model (documentation and tests; the kernels use the closed forms below)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def imu_vector_field(R, v, p, w0, w1, w2, a0, a1, a2, gz, F):
    """The 5×5 tangent Ẋ = f(X) of the IMU dynamics: Ṙ = R[ω]×, v̇ = R a + g, ṗ = v (bias-free ω, a)."""
    zero = F.dtype.type(0.0)
    for i in range(5):
        for j in range(5):
            F[i, j] = zero
    for i in range(3):
        F[i, 0] = R[i, 1] * w2 - R[i, 2] * w1
        F[i, 1] = R[i, 2] * w0 - R[i, 0] * w2
        F[i, 2] = R[i, 0] * w1 - R[i, 1] * w0
        F[i, 3] = R[i, 0] * a0 + R[i, 1] * a1 + R[i, 2] * a2
        F[i, 4] = v[i]
    F[2, 3] += gz


@njit(cache=True)
def _skew_times(a0, a1, a2, M, out):
    """out = [a]× M (3×3)."""
    for j in range(3):
        m0, m1, m2 = M[0, j], M[1, j], M[2, j]
        out[0, j] = a1 * m2 - a2 * m1
        out[1, j] = a2 * m0 - a0 * m2
        out[2, j] = a0 * m1 - a1 * m0


@njit(cache=True)
def error_dynamics(x, lay, prm, org, A, G):
    """Dense continuous-time A (n×n) and noise input G (n × (6 + n − 9)) of the error state.

    Noise vector w = (n_g, n_a, one white input per bias state); ξ̇ = A ξ + G w, where the true
    rates are ω_m − b_g − n_g and f_m − b_a − n_a. Used by tests; ``cov_core`` is the fast form.
    """
    n = A.shape[0]
    T = A.dtype.type
    zero = T(0.0)
    one = T(1.0)
    ia, iv, ip = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_POS]
    ea, ev, ep = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_POS + 1]
    eg, eb = lay[2 * BLK_BG + 1], lay[2 * BLK_BA + 1]
    for i in range(n):
        for j in range(n):
            A[i, j] = zero
        for j in range(G.shape[1]):
            G[i, j] = zero
    R = np.empty((3, 3), A.dtype)
    W = np.empty((3, 3), A.dtype)
    quat_to_rot(x[ia:ia + 4], R)
    gz = prm[PRM_GRAVITY]
    # A_ξξ: ρ̇_v = [g]× φ, ρ̇_p = ρ_v
    A[ev, ea + 1] = -gz
    A[ev + 1, ea] = gz
    for k in range(3):
        A[ep + k, ev + k] = one
    # bias columns: −Ad_X̂ restricted to (δb_g, δb_a)
    for i in range(3):
        for k in range(3):
            A[ea + i, eg + k] = -R[i, k]
            A[ev + i, eb + k] = -R[i, k]
            G[ea + i, k] = -R[i, k]
            G[ev + i, 3 + k] = -R[i, k]
    _skew_times(x[iv], x[iv + 1], x[iv + 2], R, W)
    for i in range(3):
        for k in range(3):
            A[ev + i, eg + k] = -W[i, k]
            G[ev + i, k] = -W[i, k]
    _skew_times(x[ip] - org[0], x[ip + 1] - org[1], x[ip + 2] - org[2], R, W)
    for i in range(3):
        for k in range(3):
            A[ep + i, eg + k] = -W[i, k]
            G[ep + i, k] = -W[i, k]
    # bias states: one white input each; GM decay for the GNSS bias
    c = 6
    for e in range(n):
        if (e >= ea and e < ea + 3) or (e >= ev and e < ev + 3) or (e >= ep and e < ep + 3):
            continue
        G[e, c] = one
        c += 1
    en = lay[2 * BLK_GNSSB + 1]
    if en >= 0:
        for k in range(3):
            A[en + k, en + k] = -one / prm[PRM_GNSS_BIAS_TAU]


# --------------------------------------------------------------------------------------------
# nominal propagation: exact on SE₂(3) for a sample held constant over its interval
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _gamma_coeffs(th2, T):
    """a = (1 − cos θ)/θ², b = (θ − sin θ)/θ³, c = (θ² + 2 cos θ − 2)/(2θ⁴) (series below 0.1 rad)."""
    if th2 < T(1e-2):
        a = T(0.5) - th2 * (T(1.0 / 24) - th2 * (T(1.0 / 720) - th2 * T(1.0 / 40320)))
        b = T(1.0 / 6) - th2 * (T(1.0 / 120) - th2 * (T(1.0 / 5040) - th2 * T(1.0 / 362880)))
        c = T(1.0 / 24) - th2 * (T(1.0 / 720) - th2 * (T(1.0 / 40320) - th2 * T(1.0 / 3628800)))
    else:
        th = np.sqrt(th2)
        sh = np.sin(T(0.5) * th)
        cth = np.cos(th)
        a = T(2.0) * sh * sh / th2
        b = (th - np.sin(th)) / (th2 * th)
        c = (th2 + T(2.0) * cth - T(2.0)) / (T(2.0) * th2 * th2)
    return a, b, c


@njit(cache=True)
def nominal_step(x, xc, lay, prm, g0, g1, g2, a0, a1, a2, dt):
    """Integrate one IMU sample (ω_m, f_m held over (t − dt, t]) into x, exactly on SE₂(3)::

        R⁺ = R Exp(φ),  v⁺ = v + R Γ₁(φ) f dt + g dt,  p⁺ = p + v dt + R Γ₂(φ) f dt² + ½ g dt²
        φ = ω dt, Γ₁ = I + a[φ]× + b[φ]×² (= J_l), Γ₂ = ½ I + b[φ]× + c[φ]×²
    v and p are summed with Kahan compensation in xc (v: xc[0:3], p: xc[3:6]): in float32 30 km
    from home one ulp of p is 4 mm while a 1 ms step moves 5 cm. Scalar form, no views.
    """
    T = x.dtype.type
    half = T(0.5)
    ia, iv, ip = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_POS]
    ig, ib = lay[2 * BLK_BG], lay[2 * BLK_BA]
    p0, p1, p2 = (g0 - x[ig]) * dt, (g1 - x[ig + 1]) * dt, (g2 - x[ig + 2]) * dt
    f0, f1, f2 = a0 - x[ib], a1 - x[ib + 1], a2 - x[ib + 2]
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    ca, cb, cc = _gamma_coeffs(th2, T)
    c10 = p1 * f2 - p2 * f1          # φ × f
    c11 = p2 * f0 - p0 * f2
    c12 = p0 * f1 - p1 * f0
    c20 = p1 * c12 - p2 * c11        # φ × (φ × f)
    c21 = p2 * c10 - p0 * c12
    c22 = p0 * c11 - p1 * c10
    u0, u1, u2 = f0 + ca * c10 + cb * c20, f1 + ca * c11 + cb * c21, f2 + ca * c12 + cb * c22
    s0, s1, s2 = half * f0 + cb * c10 + cc * c20, half * f1 + cb * c11 + cc * c21, half * f2 + cb * c12 + cc * c22
    qw, qx, qy, qz = x[ia], x[ia + 1], x[ia + 2], x[ia + 3]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_rot_s(x, qw, qx, qy, qz)
    gz = prm[PRM_GRAVITY]
    dt2 = dt * dt
    v0, v1, v2 = x[iv], x[iv + 1], x[iv + 2]
    _kahan(x, iv, xc, 0, (r00 * u0 + r01 * u1 + r02 * u2) * dt)
    _kahan(x, iv + 1, xc, 1, (r10 * u0 + r11 * u1 + r12 * u2) * dt)
    _kahan(x, iv + 2, xc, 2, (r20 * u0 + r21 * u1 + r22 * u2 + gz) * dt)
    _kahan(x, ip, xc, 3, v0 * dt + (r00 * s0 + r01 * s1 + r02 * s2) * dt2)
    _kahan(x, ip + 1, xc, 4, v1 * dt + (r10 * s0 + r11 * s1 + r12 * s2) * dt2)
    _kahan(x, ip + 2, xc, 5, v2 * dt + (r20 * s0 + r21 * s1 + r22 * s2 + half * gz) * dt2)
    dw, dx_, dy, dz = quat_exp_s(x, p0, p1, p2)
    nw, nx, ny, nz = quat_mul_s(qw, qx, qy, qz, dw, dx_, dy, dz)
    nrm = np.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    x[ia] = nw / nrm
    x[ia + 1] = nx / nrm
    x[ia + 2] = ny / nrm
    x[ia + 3] = nz / nrm


@njit(cache=True, inline="always")   # called with constant slots: no per-literal compiles
def _kahan(x, i, c, j, inc):
    """x[i] += inc, compensated: c[j] keeps the low-order part lost by the last addition."""
    y = inc - c[j]
    t = x[i] + y
    c[j] = (t - x[i]) - y
    x[i] = t


# --------------------------------------------------------------------------------------------
# covariance propagation
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _is_xi(e, ea, ev, ep):
    return (e >= ea and e < ea + 3) or (e >= ev and e < ev + 3) or (e >= ep and e < ep + 3)


@njit(cache=True)
def _add_skew_pair(P, r, c, s, a0, a1, a2):
    """P[r:r+3, c:c+3] += s[a]× and P[c:c+3, r:r+3] += (s[a]×)ᵀ."""
    P[r, c + 1] -= s * a2
    P[r, c + 2] += s * a1
    P[r + 1, c] += s * a2
    P[r + 1, c + 2] -= s * a0
    P[r + 2, c] -= s * a1
    P[r + 2, c + 1] += s * a0
    P[c + 1, r] -= s * a2
    P[c + 2, r] += s * a1
    P[c, r + 1] += s * a2
    P[c + 2, r + 1] -= s * a0
    P[c, r + 2] -= s * a1
    P[c + 1, r + 2] += s * a0


@njit(cache=True)
def add_imu_noise(P, lay, qg, qa, vm0, vm1, vm2, pr0, pr1, pr2, M):
    """P_ξξ += Ad_X̂ diag(qg I, qa I, 0) Ad_X̂ᵀ: rate noise qg and specific-force noise qa (variances)
    mapped into the invariant error at v̂ = vm and p̂ − o = pr. M (3×3) is scratch."""
    ea, ev, ep = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_POS + 1]
    vv = vm0 * vm0 + vm1 * vm1 + vm2 * vm2
    pp = pr0 * pr0 + pr1 * pr1 + pr2 * pr2
    vp = vm0 * pr0 + vm1 * pr1 + vm2 * pr2
    M[0, 0], M[0, 1], M[0, 2] = vm0, vm1, vm2
    M[1, 0], M[1, 1], M[1, 2] = pr0, pr1, pr2
    for i in range(3):
        P[ea + i, ea + i] += qg
        P[ev + i, ev + i] += qa + qg * vv
        P[ep + i, ep + i] += qg * pp
        P[ev + i, ep + i] += qg * vp
        P[ep + i, ev + i] += qg * vp
        for j in range(3):
            # Q_vv −= qg v vᵀ ; Q_pp −= qg p pᵀ ; Q_vp −= qg p_i v_j
            P[ev + i, ev + j] -= qg * M[0, i] * M[0, j]
            P[ep + i, ep + j] -= qg * M[1, i] * M[1, j]
            P[ev + i, ep + j] -= qg * M[1, i] * M[0, j]
            P[ep + j, ev + i] -= qg * M[1, i] * M[0, j]
    # Q_φv = −qg [v]×, Q_φp = −qg [p]× (and their transposes)
    _add_skew_pair(P, ea, ev, -qg, vm0, vm1, vm2)
    _add_skew_pair(P, ea, ep, -qg, pr0, pr1, pr2)


@njit(cache=True)
def cov_core(P, lay, prm, Rm, vm0, vm1, vm2, pr0, pr1, pr2, d0, d1, d2, dt, Tr, C, M):
    """P ← Φ P Φᵀ + Q_d over Δt, by blocks, then symmetrised.

    Rm, vm: R̂ and v̂ at the middle of the interval; pr = p̂_mid − o_new; d = o_new − o_old (the
    origin move folded into Φ: ρ_p ← ρ_p − [d]× φ). Scratch: Tr (9×n), C (3×3×3), M (3×3).
    """
    n = P.shape[0]
    T = P.dtype.type
    half = T(0.5)
    ea, ev, ep = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_POS + 1]
    eg, eb = lay[2 * BLK_BG + 1], lay[2 * BLK_BA + 1]
    gz = prm[PRM_GRAVITY]
    hdt = half * dt
    dt2h = half * dt * dt
    dt3s = dt * dt * dt / T(6.0)
    # W_v = [v]× R, W_p = [pr]× R, W_g = [g]× R (g = (0, 0, gz): rows (−gz R₁, gz R₀, 0))
    for j in range(3):
        r0, r1, r2 = Rm[0, j], Rm[1, j], Rm[2, j]
        wv0 = vm1 * r2 - vm2 * r1
        wv1 = vm2 * r0 - vm0 * r2
        wv2 = vm0 * r1 - vm1 * r0
        wp0 = pr1 * r2 - pr2 * r1
        wp1 = pr2 * r0 - pr0 * r2
        wp2 = pr0 * r1 - pr1 * r0
        wg0 = -gz * r1
        wg1 = gz * r0
        # C0 = −R Δt ; C1 = −Δt W_v − ½Δt² W_g ; C2 = −Δt W_p − ½Δt² W_v − Δt³/6 W_g
        C[0, 0, j] = -dt * r0
        C[0, 1, j] = -dt * r1
        C[0, 2, j] = -dt * r2
        C[1, 0, j] = -dt * wv0 - dt2h * wg0
        C[1, 1, j] = -dt * wv1 - dt2h * wg1
        C[1, 2, j] = -dt * wv2
        C[2, 0, j] = -dt * wp0 - dt2h * wv0 - dt3s * wg0
        C[2, 1, j] = -dt * wp1 - dt2h * wv1 - dt3s * wg1
        C[2, 2, j] = -dt * wp2 - dt2h * wv2
    # M = ½ G Δt² − [d]×   (ρ_p ← φ);  E = G Δt (ρ_v ← φ) has two entries: E01 = −gz Δt, E10 = gz Δt
    gdt = gz * dt
    gdt2 = gz * dt2h
    M[0, 0] = T(0.0)
    M[0, 1] = -gdt2 + d2
    M[0, 2] = -d1
    M[1, 0] = gdt2 - d2
    M[1, 1] = T(0.0)
    M[1, 2] = d0
    M[2, 0] = d1
    M[2, 1] = -d0
    M[2, 2] = T(0.0)

    # ---- Tr = Φ[ξ rows, :] P   (9 × n) ----
    for j in range(n):
        f0, f1, f2 = P[ea, j], P[ea + 1, j], P[ea + 2, j]
        g0, g1, g2 = P[eg, j], P[eg + 1, j], P[eg + 2, j]
        a0, a1, a2 = P[eb, j], P[eb + 1, j], P[eb + 2, j]
        for i in range(3):
            c0g = C[0, i, 0] * g0 + C[0, i, 1] * g1 + C[0, i, 2] * g2
            c0a = C[0, i, 0] * a0 + C[0, i, 1] * a1 + C[0, i, 2] * a2
            c1g = C[1, i, 0] * g0 + C[1, i, 1] * g1 + C[1, i, 2] * g2
            c2g = C[2, i, 0] * g0 + C[2, i, 1] * g1 + C[2, i, 2] * g2
            Tr[i, j] = P[ea + i, j] + c0g
            Tr[3 + i, j] = P[ev + i, j] + c1g + c0a
            Tr[6 + i, j] = P[ep + i, j] + dt * P[ev + i, j] + M[i, 0] * f0 + M[i, 1] * f1 + M[i, 2] * f2 \
                + c2g + hdt * c0a
        Tr[3, j] -= gdt * f1
        Tr[4, j] += gdt * f0

    # ---- ξξ block: P'[ξ_r, ξ] = Tr[r, :] Φ[ξ rows, :]ᵀ ----
    for r in range(9):
        f0, f1, f2 = Tr[r, ea], Tr[r, ea + 1], Tr[r, ea + 2]
        g0, g1, g2 = Tr[r, eg], Tr[r, eg + 1], Tr[r, eg + 2]
        a0, a1, a2 = Tr[r, eb], Tr[r, eb + 1], Tr[r, eb + 2]
        er = ea + r if r < 3 else (ev + r - 3 if r < 6 else ep + r - 6)
        for i in range(3):
            c0g = C[0, i, 0] * g0 + C[0, i, 1] * g1 + C[0, i, 2] * g2
            c0a = C[0, i, 0] * a0 + C[0, i, 1] * a1 + C[0, i, 2] * a2
            c1g = C[1, i, 0] * g0 + C[1, i, 1] * g1 + C[1, i, 2] * g2
            c2g = C[2, i, 0] * g0 + C[2, i, 1] * g1 + C[2, i, 2] * g2
            P[er, ea + i] = Tr[r, ea + i] + c0g
            P[er, ev + i] = Tr[r, ev + i] + c1g + c0a
            P[er, ep + i] = Tr[r, ep + i] + dt * Tr[r, ev + i] + M[i, 0] * f0 + M[i, 1] * f1 + M[i, 2] * f2 \
                + c2g + hdt * c0a
        P[er, ev] -= gdt * f1
        P[er, ev + 1] += gdt * f0
    # ---- ξβ block: P'[ξ, β] = Tr[:, β] D, mirrored; ββ: D P D (D = 1 except the GM bias) ----
    en = lay[2 * BLK_GNSSB + 1]
    phi_gm = T(1.0)
    if en >= 0:
        phi_gm = np.exp(-dt / prm[PRM_GNSS_BIAS_TAU])
    for c in range(n):
        if _is_xi(c, ea, ev, ep):
            continue
        dc = phi_gm if (en >= 0 and c >= en and c < en + 3) else T(1.0)
        for r in range(9):
            er = ea + r if r < 3 else (ev + r - 3 if r < 6 else ep + r - 6)
            s = Tr[r, c] * dc
            P[er, c] = s
            P[c, er] = s
    if en >= 0:
        for k in range(3):
            for c in range(n):
                if not _is_xi(c, ea, ev, ep):
                    P[en + k, c] *= phi_gm
                    P[c, en + k] *= phi_gm
    # symmetrise the ξξ block
    for r in range(9):
        er = ea + r if r < 3 else (ev + r - 3 if r < 6 else ep + r - 6)
        for s_ in range(r + 1, 9):
            es = ea + s_ if s_ < 3 else (ev + s_ - 3 if s_ < 6 else ep + s_ - 6)
            s = half * (P[er, es] + P[es, er])
            P[er, es] = s
            P[es, er] = s

    # ---- + Q_d = Ad diag(σ_g², σ_a², 0) Adᵀ Δt (mid state, new origin) + bias noise ----
    qg = prm[PRM_GYRO_NOISE] * prm[PRM_GYRO_NOISE] * dt
    qa = prm[PRM_ACCEL_NOISE] * prm[PRM_ACCEL_NOISE] * dt
    add_imu_noise(P, lay, qg, qa, vm0, vm1, vm2, pr0, pr1, pr2, M)
    add_bias_noise(P, lay, prm, dt, phi_gm)


# --------------------------------------------------------------------------------------------
# measurement models: m, nh = model(x, lay, prm, org, z, r, y, Hc, hcols, R)
# (innovation y, compact Jacobian Hc w.r.t. the error state at columns hcols; R is scratch)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _put_neg_skew(Hc, c, a0, a1, a2):
    """Hc[0:3, c:c+3] = −[a]×."""
    zero = Hc.dtype.type(0.0)
    Hc[0, c] = zero
    Hc[0, c + 1] = a2
    Hc[0, c + 2] = -a1
    Hc[1, c] = -a2
    Hc[1, c + 1] = zero
    Hc[1, c + 2] = a0
    Hc[2, c] = a1
    Hc[2, c + 1] = -a0
    Hc[2, c + 2] = zero


@njit(cache=True, inline="always")   # called with constant slots: no per-literal compiles
def _put_eye(Hc, hcols, c, e0):
    zero = Hc.dtype.type(0.0)
    one = Hc.dtype.type(1.0)
    for k in range(3):
        hcols[c + k] = e0 + k
        for i in range(3):
            Hc[i, c + k] = one if i == k else zero


@njit(cache=True)
def gnss_pos_model(x, lay, prm, org, z, r, y, Hc, hcols, R):
    """y = p + R l_b + b_gnss (left-invariant, adjoint-mapped): H_φ = −[p̂ − o + R̂ l]×, H_ρp = I, H_b = I."""
    ia, ip, ib = lay[2 * BLK_ATT], lay[2 * BLK_POS], lay[2 * BLK_GNSSB]
    ea, ep, eb = lay[2 * BLK_ATT + 1], lay[2 * BLK_POS + 1], lay[2 * BLK_GNSSB + 1]
    quat_to_rot(x[ia:ia + 4], R)
    lx, ly, lz = prm[PRM_LEVER_X], prm[PRM_LEVER_X + 1], prm[PRM_LEVER_X + 2]
    rl0 = R[0, 0] * lx + R[0, 1] * ly + R[0, 2] * lz
    rl1 = R[1, 0] * lx + R[1, 1] * ly + R[1, 2] * lz
    rl2 = R[2, 0] * lx + R[2, 1] * ly + R[2, 2] * lz
    y[0] = z[0] - (x[ip] + rl0)
    y[1] = z[1] - (x[ip + 1] + rl1)
    y[2] = z[2] - (x[ip + 2] + rl2)
    if ib >= 0:
        for i in range(3):
            y[i] -= x[ib + i]
    for k in range(3):
        hcols[k] = ea + k
    _put_neg_skew(Hc, 0, x[ip] - org[0] + rl0, x[ip + 1] - org[1] + rl1, x[ip + 2] - org[2] + rl2)
    _put_eye(Hc, hcols, 3, ep)
    if ib >= 0:
        _put_eye(Hc, hcols, 6, eb)
        return 3, 9
    return 3, 6


@njit(cache=True)
def gnss_vel_model(x, lay, prm, org, z, r, y, Hc, hcols, R):
    """y = v + R (ω × l_b), ω = ω_m − b_g: H_φ = −[v̂ + R̂ c]×, H_ρv = I, H_bg = R̂ [l]× (c = ω × l)."""
    ia, iv, ig = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_BG]
    ea, ev, eg = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_BG + 1]
    quat_to_rot(x[ia:ia + 4], R)
    lx, ly, lz = prm[PRM_LEVER_X], prm[PRM_LEVER_X + 1], prm[PRM_LEVER_X + 2]
    wx = prm[PRM_GYRO_MEAS_X] - x[ig]
    wy = prm[PRM_GYRO_MEAS_X + 1] - x[ig + 1]
    wz = prm[PRM_GYRO_MEAS_X + 2] - x[ig + 2]
    cx = wy * lz - wz * ly
    cy = wz * lx - wx * lz
    cz = wx * ly - wy * lx
    h0 = x[iv] + R[0, 0] * cx + R[0, 1] * cy + R[0, 2] * cz
    h1 = x[iv + 1] + R[1, 0] * cx + R[1, 1] * cy + R[1, 2] * cz
    h2 = x[iv + 2] + R[2, 0] * cx + R[2, 1] * cy + R[2, 2] * cz
    y[0] = z[0] - h0
    y[1] = z[1] - h1
    y[2] = z[2] - h2
    for k in range(3):
        hcols[k] = ea + k
        hcols[6 + k] = eg + k
    _put_neg_skew(Hc, 0, h0, h1, h2)
    _put_eye(Hc, hcols, 3, ev)
    for i in range(3):
        Hc[i, 6] = R[i, 1] * lz - R[i, 2] * ly
        Hc[i, 7] = R[i, 2] * lx - R[i, 0] * lz
        Hc[i, 8] = R[i, 0] * ly - R[i, 1] * lx
    return 3, 9


@njit(cache=True)
def baro_model(x, lay, prm, org, z, r, y, Hc, hcols, R):
    """y = −p_d + b_baro: H_φ = [−(p̂ − o)_E, (p̂ − o)_N, 0], H_ρp,d = −1, H_bbaro = 1."""
    ip, ib = lay[2 * BLK_POS], lay[2 * BLK_BAROB]
    ea, ep, eb = lay[2 * BLK_ATT + 1], lay[2 * BLK_POS + 1], lay[2 * BLK_BAROB + 1]
    one = x.dtype.type(1.0)
    h = -x[ip + 2]
    if ib >= 0:
        h += x[ib]
    y[0] = z[0] - h
    hcols[0] = ea
    hcols[1] = ea + 1
    hcols[2] = ep + 2
    Hc[0, 0] = -(x[ip + 1] - org[1])
    Hc[0, 1] = x[ip] - org[0]
    Hc[0, 2] = -one
    if ib >= 0:
        hcols[3] = eb
        Hc[0, 3] = one
        return 1, 4
    return 1, 3


@njit(cache=True)
def mag_model(x, lay, prm, org, z, r, y, Hc, hcols, R):
    """Invariant form: y = R̂ (z − b̂_mag) − m_n ≈ [m_n]× φ + R̂ δb_mag (noise R̂ N R̂ᵀ = σ² I).

    With unequal per-axis variances the rows are rotated back by R̂ᵀ (body-frame innovation),
    the same update with the diagonal N it was given.
    """
    ia, ib = lay[2 * BLK_ATT], lay[2 * BLK_MAGB]
    ea, eb = lay[2 * BLK_ATT + 1], lay[2 * BLK_MAGB + 1]
    quat_to_rot(x[ia:ia + 4], R)
    zero = x.dtype.type(0.0)
    m0, m1, m2 = prm[PRM_MAG_N], prm[PRM_MAG_N + 1], prm[PRM_MAG_N + 2]
    b0, b1, b2 = zero, zero, zero
    if ib >= 0:
        b0, b1, b2 = x[ib], x[ib + 1], x[ib + 2]
    u0, u1, u2 = z[0] - b0, z[1] - b1, z[2] - b2
    iso = r[0] == r[1] and r[1] == r[2]
    for k in range(3):
        hcols[k] = ea + k
    if iso:
        for i in range(3):
            y[i] = R[i, 0] * u0 + R[i, 1] * u1 + R[i, 2] * u2
        y[0] -= m0
        y[1] -= m1
        y[2] -= m2
        _put_neg_skew(Hc, 0, -m0, -m1, -m2)           # [m_n]×
        if ib >= 0:
            for k in range(3):
                hcols[3 + k] = eb + k
                for i in range(3):
                    Hc[i, 3 + k] = R[i, k]
            return 3, 6
        return 3, 3
    # body frame: y_b = z − b̂ − R̂ᵀ m_n, H_φ = R̂ᵀ [m_n]×, H_b = I
    for i in range(3):
        y[i] = z[i] - (R[0, i] * m0 + R[1, i] * m1 + R[2, i] * m2) - (b0 if i == 0 else (b1 if i == 1 else b2))
    for i in range(3):
        # (R̂ᵀ[m]×)[i, :] = column i of R̂, crossed: (Rᵀ[m]×)_{ij} = (r_i × ... ) written out
        r0, r1, r2 = R[0, i], R[1, i], R[2, i]
        Hc[i, 0] = r1 * m2 - r2 * m1
        Hc[i, 1] = r2 * m0 - r0 * m2
        Hc[i, 2] = r0 * m1 - r1 * m0
    if ib >= 0:
        _put_eye(Hc, hcols, 3, eb)
        return 3, 6
    return 3, 3


# --------------------------------------------------------------------------------------------
# injection X⁺ = Exp(δ) X̂ and the reset P ← G P Gᵀ, G = I + ½ ad_δ
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _reset_vec(f0, f1, f2, v0, v1, v2, p0, p1, p2, h, dx, ea, ev, ep, out9):
    """out9 = (I + ½ ad_δ) (f, v, p) for δ = dx; h = ½."""
    t0, t1, t2 = h * dx[ea], h * dx[ea + 1], h * dx[ea + 2]
    s0, s1, s2 = h * dx[ev], h * dx[ev + 1], h * dx[ev + 2]
    u0, u1, u2 = h * dx[ep], h * dx[ep + 1], h * dx[ep + 2]
    out9[0] = f0 + t1 * f2 - t2 * f1
    out9[1] = f1 + t2 * f0 - t0 * f2
    out9[2] = f2 + t0 * f1 - t1 * f0
    out9[3] = v0 + s1 * f2 - s2 * f1 + t1 * v2 - t2 * v1
    out9[4] = v1 + s2 * f0 - s0 * f2 + t2 * v0 - t0 * v2
    out9[5] = v2 + s0 * f1 - s1 * f0 + t0 * v1 - t1 * v0
    out9[6] = p0 + u1 * f2 - u2 * f1 + t1 * p2 - t2 * p1
    out9[7] = p1 + u2 * f0 - u0 * f2 + t2 * p0 - t0 * p2
    out9[8] = p2 + u0 * f1 - u1 * f0 + t0 * p1 - t1 * p0


@njit(cache=True)
def inject(x, dx, P, lay, org, q1, q2, R, J, tmp):
    """x ← Exp(δ) x̂ on SE₂(3) (about the origin o), biases additive; then P ← G P Gᵀ."""
    n = P.shape[0]
    half = P.dtype.type(0.5)
    ia, iv, ip = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_POS]
    ea, ev, ep = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_POS + 1]
    f0, f1, f2 = dx[ea], dx[ea + 1], dx[ea + 2]
    quat_exp(f0, f1, f2, q1)
    quat_to_rot(q1, R)
    so3_left_jacobian(f0, f1, f2, J)
    quat_mul(q1, x[ia:ia + 4], q2)
    quat_normalise(q2)
    for k in range(4):
        x[ia + k] = q2[k]
    v0, v1, v2 = x[iv], x[iv + 1], x[iv + 2]
    p0, p1, p2 = x[ip] - org[0], x[ip + 1] - org[1], x[ip + 2] - org[2]
    for i in range(3):
        x[iv + i] = R[i, 0] * v0 + R[i, 1] * v1 + R[i, 2] * v2 \
            + J[i, 0] * dx[ev] + J[i, 1] * dx[ev + 1] + J[i, 2] * dx[ev + 2]
        # p⁺ = o + Exp(φ)(p̂ − o) + J ρ_p, written as p̂ + (Exp(φ) − I)(p̂ − o) + J ρ_p
        x[ip + i] += R[i, 0] * p0 + R[i, 1] * p1 + R[i, 2] * p2 - (p0 if i == 0 else (p1 if i == 1 else p2)) \
            + J[i, 0] * dx[ep] + J[i, 1] * dx[ep + 1] + J[i, 2] * dx[ep + 2]
    one = P.dtype.type(1.0)
    for b in ADDITIVE:
        add_block(x, dx, one, lay, b)
    # G = I + ½ ad_δ on the ξ block: rows, then columns
    for j in range(n):
        _reset_vec(P[ea, j], P[ea + 1, j], P[ea + 2, j], P[ev, j], P[ev + 1, j], P[ev + 2, j],
                   P[ep, j], P[ep + 1, j], P[ep + 2, j], half, dx, ea, ev, ep, tmp)
        for k in range(3):
            P[ea + k, j] = tmp[k]
            P[ev + k, j] = tmp[3 + k]
            P[ep + k, j] = tmp[6 + k]
    for i in range(n):
        _reset_vec(P[i, ea], P[i, ea + 1], P[i, ea + 2], P[i, ev], P[i, ev + 1], P[i, ev + 2],
                   P[i, ep], P[i, ep + 1], P[i, ep + 2], half, dx, ea, ev, ep, tmp)
        for k in range(3):
            P[i, ea + k] = tmp[k]
            P[i, ev + k] = tmp[3 + k]
            P[i, ep + k] = tmp[6 + k]


# --------------------------------------------------------------------------------------------
# one fusion
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def fuse_one(x, P, prm, lay, org, st, wk, hcols, kind, t_us, z, r, var_min, var_max):
    n = P.shape[0]
    S, G, HP, Kt, Bt, u, y, Hc, dx, R, q1, q2, J, tmp, Tr, C, M = _work(wk, n)
    if kind == MEAS_GNSS_POS:
        m, nh = gnss_pos_model(x, lay, prm, org, z, r, y, Hc, hcols, R)
    elif kind == MEAS_GNSS_VEL:
        m, nh = gnss_vel_model(x, lay, prm, org, z, r, y, Hc, hcols, R)
    elif kind == MEAS_BARO:
        m, nh = baro_model(x, lay, prm, org, z, r, y, Hc, hcols, R)
    elif kind == MEAS_MAG:
        m, nh = mag_model(x, lay, prm, org, z, r, y, Hc, hcols, R)
    else:
        return -1
    code = kalman_update(P, y, Hc, hcols, nh, r, m, prm[PRM_GATE0 + kind], var_min, var_max,
                         dx, S, G, HP, Kt, Bt, u, st, kind, t_us)
    if code == 0:
        inject(x, dx, P, lay, org, q1, q2, R, J, tmp)
    return code


# --------------------------------------------------------------------------------------------
# the per-IMU-sample step: buffer, horizon, covariance, fusion, output predictor
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def _flush_cov(x, P, lay, prm, iv, acc, wk):
    """Covariance prediction over the accumulated samples (mid-interval B), origin → horizon p̂."""
    cnt = iv[IV_COV_N]
    if cnt == 0:
        return
    n = P.shape[0]
    T = x.dtype.type
    R, q1, q2, Tr, C, M = _cov_work(wk, n)
    ia, iv_, ip = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_POS]
    half = T(0.5)
    dt = acc[6]
    inv = T(1.0) / T(cnt)
    w0, w1, w2 = acc[0] * inv, acc[1] * inv, acc[2] * inv
    f0, f1, f2 = acc[3] * inv, acc[4] * inv, acc[5] * inv
    # mid-interval attitude and velocity, position relative to the new origin (the horizon p̂)
    hdt = half * dt
    quat_exp(-w0 * hdt, -w1 * hdt, -w2 * hdt, q1)
    quat_mul(x[ia:ia + 4], q1, q2)
    quat_to_rot(q2, R)
    a0 = R[0, 0] * f0 + R[0, 1] * f1 + R[0, 2] * f2
    a1 = R[1, 0] * f0 + R[1, 1] * f1 + R[1, 2] * f2
    a2 = R[2, 0] * f0 + R[2, 1] * f1 + R[2, 2] * f2 + prm[PRM_GRAVITY]
    vm0, vm1, vm2 = x[iv_] - hdt * a0, x[iv_ + 1] - hdt * a1, x[iv_ + 2] - hdt * a2
    k8 = dt * dt / T(8.0)
    pr0 = -hdt * x[iv_] + k8 * a0
    pr1 = -hdt * x[iv_ + 1] + k8 * a1
    pr2 = -hdt * x[iv_ + 2] + k8 * a2
    org = acc[ACC_ORG:ACC_ORG + 3]
    d0, d1, d2 = x[ip] - org[0], x[ip + 1] - org[1], x[ip + 2] - org[2]
    cov_core(P, lay, prm, R, vm0, vm1, vm2, pr0, pr1, pr2, d0, d1, d2, dt, Tr, C, M)
    org[0] = x[ip]
    org[1] = x[ip + 1]
    org[2] = x[ip + 2]
    for k in range(7):
        acc[k] = T(0.0)
    iv[IV_COV_N] = 0
    iv[IV_N_COVP] += 1


@njit(cache=True)
def _gap_noise(x, P, lay, prm, wk, dt):
    """Unknown manoeuvre while a time jump of dt was bridged with the held sample (just flushed,
    so o = p̂): rate σ_ω dt and specific force σ_a dt as one-off noise, mapped by Ad_X̂, plus
    (σ_a dt²/2)² on the position. Mirrors the ESKF's gap model."""
    n = P.shape[0]
    R, q1, q2, Tr, C, M = _cov_work(wk, n)
    iv_ = lay[2 * BLK_VEL]
    ep = lay[2 * BLK_POS + 1]
    zero = x.dtype.type(0.0)
    sa = prm[PRM_GAP_ACCEL] * dt
    sw = prm[PRM_GAP_RATE] * dt
    sp = x.dtype.type(0.5) * sa * dt
    add_imu_noise(P, lay, sw * sw, sa * sa, x[iv_], x[iv_ + 1], x[iv_ + 2], zero, zero, zero, M)
    for k in range(3):
        P[ep + k, ep + k] += sp * sp


@njit(cache=True)
def _repropagate(x, xc, xo, xoc, lay, prm, iv, imu_t, imu_d):
    """The exact output predictor: xo ← x propagated through every buffered IMU sample after the
    horizon (the engine's hz_replay gives the rows and intervals)."""
    T = x.dtype.type
    for k in range(x.shape[0]):
        xo[k] = x[k]
    for k in range(N_COMP):
        xoc[k] = xc[k]
    us = T(1e-6)
    for k in range(iv[IV_COUNT]):
        s, dt_us = hz_replay(iv, imu_t, k)
        nominal_step(xo, xoc, lay, prm, imu_d[s, 0], imu_d[s, 1], imu_d[s, 2],
                     imu_d[s, 3], imu_d[s, 4], imu_d[s, 5], T(dt_us) * us)


FUSION_DUE = -2       # inekf_step: the horizon reached a queued measurement; call inekf_resume

# The per-sample entry points (inekf_step, _horizon_advance, inekf_resume, inekf_push) are compiled
# with ``_nrt=False`` and carve their views with kernel_common's intrinsics (~6 ns a view): the
# buffers then carry no NRT meminfo, so no view in the call tree costs atomic reference counting.
_fv, _fm, _iv = fvec_nonrt, fmat_nonrt, ivec_nonrt


@njit(cache=True, _nrt=False)
def inekf_step(fb, ib, t_us, gyro, accel):
    """Accept one IMU sample (sample time t_us; gyro rad/s and accel m/s², body FRD, 3-vectors).

    Returns 0 (done), −1 if the sample was rejected (non-finite, out of range, or time not
    increasing; counted, nothing else changes), or FUSION_DUE when the horizon has reached a
    queued measurement's sample time: the caller then runs ``inekf_resume`` (which needs the
    status record; keeping it out of this per-sample call saves ≈ 0.4 µs of dispatch). The
    horizon is core/horizon.py's, with a gap bridged as one step (``split_gaps`` = 0).
    """
    T = fb.dtype.type
    iv = _iv(ib, S_IV)
    prm = _fv(fb, ib, S_PRM)
    code, t_prev_out, g0, g1, g2, a0, a1, a2 = hz_accept(
        iv, prm, _iv(ib, S_IMUT), _iv(ib, S_IMUF), _fm(fb, ib, S_IMUD), t_us,
        T(gyro[0]), T(gyro[1]), T(gyro[2]), T(accel[0]), T(accel[1]), T(accel[2]))
    if code <= 0:
        return code
    prm[PRM_GYRO_MEAS_X] = g0
    prm[PRM_GYRO_MEAS_X + 1] = g1
    prm[PRM_GYRO_MEAS_X + 2] = g2
    # output predictor: advance the current-time state by this sample (or the held one)
    nominal_step(_fv(fb, ib, S_XO), _fv(fb, ib, S_XOC), _iv(ib, S_LAY), prm, g0, g1, g2, a0, a1, a2,
                 T(t_us - t_prev_out) * T(1e-6))
    if _horizon_advance(fb, ib):
        return FUSION_DUE
    return 0


@njit(cache=True, _nrt=False)
def _horizon_advance(fb, ib):
    """Move the delayed horizon through the buffered samples up to t_last − delay (the engine's
    HZ_SAMPLE / HZ_GAP events). Stops (returns True) when a queued measurement is due (HZ_FUSE)."""
    T = fb.dtype.type
    iv = _iv(ib, S_IV)
    imu_t = _iv(ib, S_IMUT)
    if not hz_pending(iv, imu_t):
        return False
    imu_f = _iv(ib, S_IMUF)
    mq_t = _iv(ib, S_MQT)
    mq_k = _iv(ib, S_MQK)
    imu_d = _fm(fb, ib, S_IMUD)
    lay = _iv(ib, S_LAY)
    prm = _fv(fb, ib, S_PRM)
    x = _fv(fb, ib, S_X)
    xc = _fv(fb, ib, S_XC)
    acc = _fv(fb, ib, S_ACC)
    ig, iba = lay[2 * BLK_BG], lay[2 * BLK_BA]
    us = T(1e-6)
    while True:
        ev, s, t_a, t_b = hz_next(iv, imu_t, imu_f, mq_t, mq_k, 0)
        if ev == HZ_DONE:
            return False
        if ev == HZ_FUSE:
            return True
        dt = T(t_b - t_a) * us
        gap = ev == HZ_GAP
        if gap:                         # flush the ordinary samples first: the gap is its own step
            _cov_packed(fb, ib, T(0.0))
        nominal_step(x, xc, lay, prm, imu_d[s, 0], imu_d[s, 1], imu_d[s, 2],
                     imu_d[s, 3], imu_d[s, 4], imu_d[s, 5], dt)
        acc[0] += imu_d[s, 0] - x[ig]
        acc[1] += imu_d[s, 1] - x[ig + 1]
        acc[2] += imu_d[s, 2] - x[ig + 2]
        acc[3] += imu_d[s, 3] - x[iba]
        acc[4] += imu_d[s, 4] - x[iba + 1]
        acc[5] += imu_d[s, 5] - x[iba + 2]
        acc[6] += dt
        iv[IV_COV_N] += 1
        if gap:
            _cov_packed(fb, ib, dt)
        elif iv[IV_COV_N] >= iv[IV_DECIM]:
            _cov_packed(fb, ib, T(0.0))


@njit(cache=True, _nrt=False)
def inekf_resume(fb, ib, st):
    """After FUSION_DUE: fuse what is due, finish the horizon advance, re-run the output predictor.

    Returns the number of fusions attempted (≥ 1).
    """
    nf = 0
    while True:
        nf += _fuse_due(fb, ib, st)
        if not _horizon_advance(fb, ib):
            break
    _repropagate(_fv(fb, ib, S_X), _fv(fb, ib, S_XC), _fv(fb, ib, S_XO), _fv(fb, ib, S_XOC), _iv(ib, S_LAY),
                 _fv(fb, ib, S_PRM), _iv(ib, S_IV), _iv(ib, S_IMUT), _fm(fb, ib, S_IMUD))
    return nf


@njit(cache=True)
def _cov_packed(fb, ib, gap_dt):
    """Covariance prediction over the accumulated samples; for a bridged time jump (gap_dt > 0)
    the manoeuvre noise over it is added."""
    x = fvec(fb, ib, S_X)
    P = fmat(fb, ib, S_P)
    lay = ivec(ib, S_LAY)
    prm = fvec(fb, ib, S_PRM)
    wk = fvec(fb, ib, S_WK)
    _flush_cov(x, P, lay, prm, ivec(ib, S_IV), fvec(fb, ib, S_ACC), wk)
    if gap_dt > fb.dtype.type(0.0):
        _gap_noise(x, P, lay, prm, wk, gap_dt)


@njit(cache=True)
def _fuse_due(fb, ib, st):
    """Fuse, oldest first, every queued measurement the engine says is due at the horizon. Returns the count."""
    x, xo, acc, prm, var_min, var_max, P, wk, imu_d, mq_z, mq_r, lay, iv, imu_t, mq_t, mq_k, hcols = _views(fb, ib)
    att, ah = attempt_view(ivec(ib, S_ATT), x), ivec(ib, S_AH)      # the attempt ring (core/attempts.py)
    org = acc[ACC_ORG:ACC_ORG + 3]
    nf = 0
    while True:
        best = hz_due(iv, mq_t, mq_k)
        if best < 0:
            break
        _flush_cov(x, P, lay, prm, iv, acc, wk)
        fuse_one(x, P, prm, lay, org, st, wk, hcols, mq_k[best], mq_t[best], mq_z[best], mq_r[best],
                 var_min, var_max)
        attempt_capture(att, ah, st)
        hz_fused(iv, mq_t, mq_k, best)
        nf += 1
    return nf


@njit(cache=True, _nrt=False)
def inekf_push(fb, ib, kind, t_us, z, r, m):
    """Queue a measurement with its sample time. Returns 0, or −1 (older than the horizon),
    −2 (queue full), −3 (unknown kind or bad dimension); each reject is counted."""
    return hz_push(_iv(ib, S_IV), _iv(ib, S_MQT), _iv(ib, S_MQK), _fm(fb, ib, S_MQZ), _fm(fb, ib, S_MQR),
                   kind, t_us, z, r, m, MEAS_MAG)


@njit(cache=True)
def inekf_start(fb, ib, t_us):
    """Mark the filter initialised with its state valid at sample time t_us (the horizon).

    Buffered IMU samples at or before t_us are dropped; the output state is propagated through
    the rest. The caller has set x, P and the local origin o.
    """
    x, xo, acc, prm, var_min, var_max, P, wk, imu_d, mq_z, mq_r, lay, iv, imu_t, mq_t, mq_k, hcols = _views(fb, ib)
    hz_start(iv, imu_t, mq_t, mq_k, t_us)
    for k in range(7):
        acc[k] = fb.dtype.type(0.0)
    xc = fvec(fb, ib, S_XC)
    xoc = fvec(fb, ib, S_XOC)
    for k in range(N_COMP):
        xc[k] = fb.dtype.type(0.0)
    _repropagate(x, xc, xo, xoc, lay, prm, iv, imu_t, imu_d)
