"""UKF on the manifold (Brossard, Barrau & Bonnabel 2020) over an ESKF layout: compiled kernels.

State: any ESKF layout (``eskf15``, ``eskf``; offsets from ``lay``, the storage-only ``comp``
block unused). Retraction and its inverse are the ESKF's right, body-frame ones (CONVENTIONS.md,
eskf_manifold.eskf_plus)::

    x ⊞ ξ = [q ⊗ Exp(ξ_θ), every other block + ξ_block]
    x ⊟ x0 = [Log(q0⁻¹ ⊗ q), differences]

Sigma points: ξ_±j = ±√(n + λ) L[:, j] with P = L Lᵀ (in-place Cholesky), weights Wᵢ = 1/(2(n + λ)),
and for the scaled UT a centre ξ₀ = 0 with weights Wm₀, Wc₀ (estimator/reference/sigma_points.py's
definitions; the cubature rule is λ = 0, Wm₀ = Wc₀ = 0, the UT with α = 1, β = 0, κ = 0). The point set
arrives as the vector ``sp`` (``SP_*`` below, built by ukf.point_params).

Propagation (every covariance interval dt with the interval's mean IMU sample): the mean is the
propagated centre x̂⁺ = f(x̂, u) (UKF-M's choice); each χ_j = x̂ ⊞ ξ_j is propagated with the same u and,
with ξ_j⁺ = f(χ_j) ⊟ x̂⁺ and ξ̄ = Σ Wᵢ ξᵢ⁺, P⁺ = Σ Wᵢ ξᵢ⁺ ξᵢ⁺ᵀ + k ξ̄ ξ̄ᵀ + Q_d: the central form (about the
propagated centre, the point the filter keeps), with k = max(β − α², 0). For β ≥ α² this is the standard
form Σ Wcᵢ (ξᵢ⁺ − ξ̄)(·)ᵀ of Brossard et al. exactly (the parallel-axis identity); for β < α² the negative
term is dropped, so P⁺ stays positive definite for any α, β, κ. Q_d is the ESKF's discretised noise
(additive in the tangent space, as ``eskf_jacobians.discrete_Q``). f is the ESKF's kinematics:
q ← q ⊗ Exp(ω dt), v ← v + (R(q ⊗ Exp(ω dt/2)) f + g) dt, p ← p + ½(v + v⁺) dt, the random-walk
biases held and the GNSS Gauss-Markov bias decayed, b ← e^{−dt/τ} b (its mean obeys the same
first-order model as its error; the ESKF's nominal step holds it instead).

Update: χ_j = x̂ ⊞ ξ_j, y_j = h(χ_j), y₀ = h(x̂), ŷ = Wm₀ y₀ + Σ Wᵢ y_j, S = Σ Wcᵢ (y_j − ŷ)(·)ᵀ + R
(the standard form, about ŷ, from which the innovation is measured) or, when Wc₀ < 0, the central form
Σ Wᵢ (y_j − y₀)(·)ᵀ + max(β − α², 0)(ŷ − y₀)(·)ᵀ + R, positive definite by construction (pitfall 19),
P_ξy = Σ Wᵢ ξ_j (y_j − ŷ)ᵀ (ξ₀ = 0), K = P_ξy S⁻¹ (Cholesky solve), x̂ ← x̂ ⊞ K(z − ŷ),
P ← P − K S Kᵀ (symmetrised). Models: the ESKF's own (estimator/models/, through
eskf_manifold.eskf_model: h(x) = −(0 − h(x))), so lever arm and bias states are handled alike.
"""

import numpy as np
from numba import njit

from estimator.core.layout import BLK_ATT, BLK_BA, BLK_BG, BLK_GNSSB, BLK_POS, BLK_VEL
from estimator.core.params import PRM_GNSS_BIAS_TAU, PRM_GRAVITY
from estimator.core.so3 import quat_exp_s, quat_mul_s, quat_rot_s
from estimator.core.update import cholesky_inplace, cholesky_solve
from estimator.eskf.manifold import BLOCK_NDX, eskf_model, eskf_plus

# the point-set vector ``sp`` (float64, built by ukf.point_params from estimator/reference/sigma_points.py)
SP_NL = 0        # n + λ: spread √(n + λ), weights Wᵢ = 1 / (2(n + λ)), i = 1..2n
SP_WM0 = 1       # the centre's mean weight Wm₀ (0 for the cubature rule and for α = 1, κ = 0)
SP_WC0 = 2       # the centre's covariance weight Wc₀ (standard form)
SP_KPRED = 3     # the ξ̄ ξ̄ᵀ coefficient of the prediction (the central form: max(β − α², 0); see ukf.py)
SP_KUPD = 4      # the e eᵀ coefficient of the update's central form: max(β − α², 0)
SP_CENTRAL = 5   # 1.0: the update's S in the central form (Wc₀ < 0); 0.0: the standard form
SP_LEN = 6


@njit(cache=True)
def _local(x, x0, lay, out):
    """out = x ⊟ x0 (ndx)."""
    for blk in range(len(BLOCK_NDX)):
        ix, ie = lay[2 * blk], lay[2 * blk + 1]
        if ix < 0 or BLOCK_NDX[blk] == 0:
            continue
        if blk == BLK_ATT:
            w, a, b, c = quat_mul_s(x0[ix], -x0[ix + 1], -x0[ix + 2], -x0[ix + 3], x[ix], x[ix + 1], x[ix + 2],
                                    x[ix + 3])
            if w < 0:
                w, a, b, c = -w, -a, -b, -c
            nv = np.sqrt(a * a + b * b + c * c)
            k = x.dtype.type(2.0) / w if nv < x.dtype.type(1e-7) else x.dtype.type(2.0) * np.arctan2(nv, w) / nv
            out[ie], out[ie + 1], out[ie + 2] = k * a, k * b, k * c
        else:
            for j in range(BLOCK_NDX[blk]):
                out[ie + j] = x[ix + j] - x0[ix + j]


@njit(cache=True)
def _propagate(x, lay, prm, g0, g1, g2, a0, a1, a2, dt):
    """The ESKF kinematics over dt, in place (plain summation); GM bias mean decayed."""
    ia, iv, ip = lay[2 * BLK_ATT], lay[2 * BLK_VEL], lay[2 * BLK_POS]
    ig, ib = lay[2 * BLK_BG], lay[2 * BLK_BA]
    half = x.dtype.type(0.5)
    w0, w1, w2 = g0 - x[ig], g1 - x[ig + 1], g2 - x[ig + 2]
    f0, f1, f2 = a0 - x[ib], a1 - x[ib + 1], a2 - x[ib + 2]
    qw, qx, qy, qz = x[ia], x[ia + 1], x[ia + 2], x[ia + 3]
    dw, dx, dy, dz = quat_exp_s(x, w0 * half * dt, w1 * half * dt, w2 * half * dt)
    mw, mx, my, mz = quat_mul_s(qw, qx, qy, qz, dw, dx, dy, dz)
    r = quat_rot_s(x, mw, mx, my, mz)
    an0 = r[0] * f0 + r[1] * f1 + r[2] * f2
    an1 = r[3] * f0 + r[4] * f1 + r[5] * f2
    an2 = r[6] * f0 + r[7] * f1 + r[8] * f2 + prm[PRM_GRAVITY]
    v0, v1, v2 = x[iv], x[iv + 1], x[iv + 2]
    x[iv] += an0 * dt
    x[iv + 1] += an1 * dt
    x[iv + 2] += an2 * dt
    x[ip] += half * (v0 + x[iv]) * dt
    x[ip + 1] += half * (v1 + x[iv + 1]) * dt
    x[ip + 2] += half * (v2 + x[iv + 2]) * dt
    ew, ex, ey, ez = quat_exp_s(x, w0 * dt, w1 * dt, w2 * dt)
    w, a, b, c = quat_mul_s(qw, qx, qy, qz, ew, ex, ey, ez)
    nq = np.sqrt(w * w + a * a + b * b + c * c)
    x[ia], x[ia + 1], x[ia + 2], x[ia + 3] = w / nq, a / nq, b / nq, c / nq
    ign = lay[2 * BLK_GNSSB]
    if ign >= 0:
        phi = np.exp(-dt / prm[PRM_GNSS_BIAS_TAU])
        for k in range(3):
            x[ign + k] *= phi


@njit(cache=True)
def _measure(x, lay, prm, kind, y, mw, Hw, yw, Hc, hcols, Rw):
    """y = h(x) through the ESKF model of ``kind`` (MEAS_* index), evaluated with z = 0; returns m."""
    for i in range(mw.shape[0]):
        mw[i] = x.dtype.type(0.0)
    m = eskf_model(kind, x, lay, prm, mw, yw, Hw, y, Hc, hcols, Rw)
    for i in range(m):
        y[i] = -yw[i]
    return m


@njit(cache=True)
def _sigma_factor(P, L):
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            L[i, j] = P[i, j] if j <= i else P.dtype.type(0.0)
    return cholesky_inplace(L, n)


@njit(cache=True)
def ukfm_predict(x, P, lay, prm, sp, qd, g0, g1, g2, a0, a1, a2, dt, L, Xs, Xi, xc, xibar):
    """One propagation over dt. sp: the point set (``SP_*``, ukf.point_params); qd (n): the diagonal
    of Q_d. Work: L (n×n), Xs (nx), Xi (2n×n), xc (nx), xibar (n).

    Returns False (state untouched) if P is not positive definite.
    """
    n = P.shape[0]
    dtp = P.dtype.type
    if not _sigma_factor(P, L):
        return False
    nl = dtp(sp[SP_NL])
    s = np.sqrt(nl)
    for i in range(x.shape[0]):
        xc[i] = x[i]
    _propagate(xc, lay, prm, g0, g1, g2, a0, a1, a2, dt)
    for j in range(n):
        for sgn in range(2):
            col = L[:, j]
            eskf_plus(x, col, s if sgn == 0 else -s, lay, Xs)
            _propagate(Xs, lay, prm, g0, g1, g2, a0, a1, a2, dt)
            _local(Xs, xc, lay, Xi[2 * j + sgn])
    w = dtp(1.0) / (dtp(2.0) * nl)
    kb = dtp(sp[SP_KPRED])
    if kb != dtp(0.0):                   # ξ̄ = Σ Wᵢ ξᵢ (the centre's ξ₀ = 0)
        for a in range(n):
            acc = dtp(0.0)
            for k in range(2 * n):
                acc += Xi[k, a]
            xibar[a] = acc * w
    for a in range(n):
        for b in range(a, n):
            acc = dtp(0.0)
            for k in range(2 * n):
                acc += Xi[k, a] * Xi[k, b]
            acc *= w
            if kb != dtp(0.0):
                acc += kb * xibar[a] * xibar[b]
            if a == b:
                acc += qd[a]
            P[a, b] = acc
            P[b, a] = acc
    for i in range(x.shape[0]):
        x[i] = xc[i]
    return True


@njit(cache=True)
def ukfm_update(x, P, lay, prm, sp, kind, z, r, L, Xs, Ys, Xi, yhat, S, Pxy, u, dxi, xc, mw, Hw, yw, Hc, hcols,
                Rw, y0):
    """Fuse one measurement (z, diagonal variances r; kind a MEAS_* index); sp the point set (``SP_*``).

    Work: Ys (2n×3), yhat, u, mw, yw, y0 (3), S (3×3), Pxy (n×3), dxi (n), Hw (3×n), Hc (≥3×≥9), hcols,
    Rw (3×3).

    Returns False (state untouched) if P or S is not positive definite.
    """
    n = P.shape[0]
    dtp = P.dtype.type
    if not _sigma_factor(P, L):
        return False
    nl = dtp(sp[SP_NL])
    s = np.sqrt(nl)
    wm0 = dtp(sp[SP_WM0])
    m = _measure(x, lay, prm, kind, y0, mw, Hw, yw, Hc, hcols, Rw)      # the centre's y₀ = h(x̂)
    for i in range(m):
        yhat[i] = dtp(0.0)
    for j in range(n):
        for sgn in range(2):
            k = 2 * j + sgn
            sj = s if sgn == 0 else -s
            for i in range(n):
                Xi[k, i] = sj * L[i, j]
            eskf_plus(x, L[:, j], sj, lay, Xs)
            _measure(Xs, lay, prm, kind, Ys[k], mw, Hw, yw, Hc, hcols, Rw)
            for i in range(m):
                yhat[i] += Ys[k, i]
    d = dtp(2.0) * nl
    for i in range(m):
        yhat[i] /= d
        if wm0 != dtp(0.0):
            yhat[i] += wm0 * y0[i]
    w = dtp(1.0) / d
    central = sp[SP_CENTRAL] != 0.0
    c0 = dtp(sp[SP_KUPD]) if central else dtp(sp[SP_WC0])
    for a in range(m):
        for b in range(m):
            acc = dtp(0.0)
            if central:                  # about y₀ (the central form): Σ Wᵢ (yᵢ − y₀)(·)ᵀ + k⁺ e eᵀ
                for k in range(2 * n):
                    acc += (Ys[k, a] - y0[a]) * (Ys[k, b] - y0[b])
                acc *= w
                if c0 != dtp(0.0):
                    acc += c0 * (yhat[a] - y0[a]) * (yhat[b] - y0[b])
            else:                        # about ŷ (the standard form), the centre weighted by Wc₀
                for k in range(2 * n):
                    acc += (Ys[k, a] - yhat[a]) * (Ys[k, b] - yhat[b])
                acc *= w
                if c0 != dtp(0.0):
                    acc += c0 * (y0[a] - yhat[a]) * (y0[b] - yhat[b])
            S[a, b] = acc + (r[a] if a == b else dtp(0.0))
    for a in range(n):
        for b in range(m):
            acc = dtp(0.0)
            for k in range(2 * n):
                acc += Xi[k, a] * (Ys[k, b] - yhat[b])
            Pxy[a, b] = acc * w
    # K S Kᵀ = Pxy S⁻¹ Pxyᵀ, so P ← P − Pxy S⁻¹ Pxyᵀ; ξ̂ = Pxy S⁻¹ (z − ŷ)
    if not cholesky_inplace(S, m):
        return False
    for i in range(m):
        u[i] = z[i] - yhat[i]
    cholesky_solve(S, m, u)
    for a in range(n):
        acc = dtp(0.0)
        for i in range(m):
            acc += Pxy[a, i] * u[i]
        dxi[a] = acc
    for b in range(n):                   # u = S⁻¹ Pxy[b]ᵀ; lower triangle of Pxy S⁻¹ Pxyᵀ, mirrored
        for i in range(m):
            u[i] = Pxy[b, i]
        cholesky_solve(S, m, u)
        for a in range(b, n):
            acc = dtp(0.0)
            for i in range(m):
                acc += Pxy[a, i] * u[i]
            P[a, b] -= acc
            if a != b:
                P[b, a] = P[a, b]
    eskf_plus(x, dxi, dtp(1.0), lay, xc)
    for i in range(x.shape[0]):
        x[i] = xc[i]
    return True
