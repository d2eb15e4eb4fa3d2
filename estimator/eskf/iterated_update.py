"""The iterated ESKF update inside the ESKF's own fusion path (``--filter iekf``). Numba, dtype-generic.

``fuse_one`` (eskf/kernels.py) calls ``iekf_fuse`` instead of the single-step update when
``prm[iterated]`` is set and the measurement model is nonlinear in the error state. It minimises
the same single-step MAP cost as iterated.py (He, Xu & Zhang 2021, the IKFoM form)::

    J(x) = ½ |x ⊟ x̄|²_{P⁻¹} + ½ |z − h(x)|²_{R⁻¹}

but in measurement space, so an iteration costs one m×m Cholesky and O(n·m·nh) products like the
plain update, not the n×n Hessian of iterated.py. At iterate x⁽ʲ⁾ = x̄ ⊞ … (linearised there:
r = z − h(x⁽ʲ⁾), H = ∂h(x⁽ʲ⁾ ⊞ δ)/∂δ, d = x⁽ʲ⁾ ⊟ x̄, A = ∂((x⁽ʲ⁾ ⊞ δ) ⊟ x̄)/∂δ = blockdiag(J_r⁻¹(d_θ), I))
the Gauss-Newton step in u = A δ is

    u = −d + K (r + H' d),   H' = H A⁻¹,   K = P H'ᵀ (H' P H'ᵀ + R)⁻¹,   δ = A⁻¹ u

(A⁻¹ = J_r(d_θ) on the attitude block only). The −d term is the prior shift, A the correction
Jacobian. The loop stops when max|δ| < ``iekf_tol`` or after ``iekf_max_iter`` steps; the last step is
always this Gauss-Newton step at the last iterate, made through the shared ``kalman_update`` with
the innovation r + H'd and Jacobian H' (Joseph form, variance floors, NaN guards), which leaves
(I − KH') P (I − KH')ᵀ + K R Kᵀ: the posterior in the chart at x̄ shifted by d. That is carried to
the iterate's tangent space, P ← A⁻¹ P A⁻ᵀ (the IKFoM posterior (I − K_δ H) A⁻¹ P A⁻ᵀ), and the step
δ is injected with the ESKF's reset P ← G P Gᵀ, G = I − [½ δθ]×. With ``iekf_max_iter = 1`` (or when
the first step is already below tolerance) this is exactly the ESKF's single-step fusion.

Step control (``iekf_mode``), for the steps before the last:
  * 0 Gauss-Newton (the classic IEKF);
  * 1 Levenberg-Marquardt damped with the prior information, |u|²_{P⁻¹} (Marquardt scaling: the
    damped step is the GN step with P/(1 + λ) and d/(1 + λ)), λ₀ = ``iekf_lm_tau``, Nielsen's rule
    (ρ > 0: accept, λ ← λ·max(1/3, 1 − (2ρ − 1)³), ν ← 2; else λ ← λν, ν ← 2ν; a rejected step
    counts as a step);
  * 2 Armijo backtracking: accept α when J(x ⊞ αδ) ≤ J(x) + c₁ α gᵀδ (c₁ = 1e-4), else halve
    (≤ 30 halvings; no descent direction or no acceptable α ends the loop).
LM and Armijo evaluate J, so they factor P once per fusion (an n×n Cholesky in the work rows).

Gate and status: the χ² gate is tested on the first iterate (the prior), exactly as the plain
update; the record keeps the prior's innovation, innovation variance, NIS and test ratio, and
``n_iter`` (steps of the last fusion, the final one included) and ``iter_sum`` (over fusions).
If a later iterate goes non-finite or the final update fails, x is restored and nothing is fused.

Linear models are not iterated: the cost is then quadratic in the chart at x̄, so the first step is
the MAP and a second linearisation would only confirm it. ``iekf_applies`` routes the baro and,
with a zero lever arm, GNSS position and velocity to the plain update (bit-identical to the ESKF);
the magnetometer, and GNSS with a lever arm (attitude-coupled), are iterated.

Work arrays: rows of the ESKF work buffer ``wk`` after the plain update's (``IT_ROWS`` + n rows of
width ≥ max(n, nx, 12)) and the second half of ``hcols``: no allocation.

Numba cache trap: slot constants come from params.py / layout.py / status.py (``make clean-cache``).
"""

import numpy as np
from numba import njit

from estimator.core.kernel_common import add_block, attitude_reset
from estimator.core.layout import BLK_ATT, BLK_BAROB, BLK_COMP
from estimator.core.params import PRM_IEKF_LM_TAU, PRM_IEKF_MAX_ITER, PRM_IEKF_MODE, PRM_IEKF_TOL, PRM_LEVER_X
from estimator.core.so3 import quat_exp_s, quat_log_s, quat_mul_s
from estimator.core.status import MEAS_BARO, MEAS_GNSS_POS, MEAS_GNSS_VEL
from estimator.core.update import cholesky_inplace, cholesky_solve, innovation_cov, innovation_nis, kalman_update
from estimator.eskf.gauss_newton import accept_trial
from estimator.models.baro import baro_model
from estimator.models.gnss_pos import gnss_pos_model
from estimator.models.gnss_vel import gnss_vel_model
from estimator.models.mag import mag_model

IEKF_GN, IEKF_LM, IEKF_ARMIJO = 0, 1, 2
IEKF_MODES = {"gn": IEKF_GN, "lm": IEKF_LM, "armijo": IEKF_ARMIJO}
ARMIJO_C1 = 1e-4
MAX_HALVINGS = 30

# rows of the iterated work block (a row slice of ``wk``)
R_XB, R_XT, R_D, R_DT, R_U, R_DL, R_PD, R_V, R_Y0, R_S0, R_YT, R_HCT = range(12)
R_L = R_HCT + 6          # n rows: Cholesky factor of P (LM, Armijo)
IT_ROWS = R_L


def it_rows(n: int) -> int:
    """Rows of the iterated work block for an n-state filter."""
    return IT_ROWS + n


# --------------------------------------------------------------------------------------------
# error injection (shared with the plain ESKF update)
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def inject_nominal(x, dx, alpha, lay):
    """x ← x ⊞ (alpha·dx) on the nominal state only (right attitude error, additive blocks).

    Shapes: x (nx) nominal, dx (n) error state, both indexed by ``lay``; alpha a scalar of x's dtype
    (alpha = 1 is the plain injection: alpha·dx is then dx exactly)."""
    ia, ea = lay[2 * BLK_ATT], lay[2 * BLK_ATT + 1]
    ew, ex, ey, ez = quat_exp_s(x, alpha * dx[ea], alpha * dx[ea + 1], alpha * dx[ea + 2])
    nw, nx, ny, nz = quat_mul_s(x[ia], x[ia + 1], x[ia + 2], x[ia + 3], ew, ex, ey, ez)
    nrm = np.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    x[ia] = nw / nrm
    x[ia + 1] = nx / nrm
    x[ia + 2] = ny / nrm
    x[ia + 3] = nz / nrm
    for b in range(1, BLK_COMP):     # every additive block (comp has no error state)
        add_block(x, dx, alpha, lay, b)


@njit(cache=True)
def inject(x, dx, P, lay):
    """x ← x ⊞ dx, then the reset Jacobian P ← G P Gᵀ with G_θθ = I − [½ δθ]× (right error)."""
    inject_nominal(x, dx, P.dtype.type(1.0), lay)
    ea = lay[2 * BLK_ATT + 1]
    attitude_reset(P, ea, dx[ea], dx[ea + 1], dx[ea + 2])


# --------------------------------------------------------------------------------------------
# pieces of the iteration
# --------------------------------------------------------------------------------------------
@njit(cache=True)
def iekf_applies(kind, prm):
    """True if ``kind`` is iterated: the magnetometer always; GNSS position / velocity only with a
    lever arm (otherwise linear in the error state, like the baro)."""
    if kind == MEAS_BARO:
        return False
    if kind == MEAS_GNSS_POS or kind == MEAS_GNSS_VEL:
        z = prm.dtype.type(0.0)
        return prm[PRM_LEVER_X] != z or prm[PRM_LEVER_X + 1] != z or prm[PRM_LEVER_X + 2] != z
    return kind >= 0 and kind <= 3


@njit(cache=True, inline="always")   # a thin switch: one compiled level fewer
def _model(kind, x, lay, prm, z, y, Hc, hcols, R):
    if kind == MEAS_GNSS_POS:
        return gnss_pos_model(x, lay, prm, z, y, Hc, hcols, R)
    if kind == MEAS_GNSS_VEL:
        return gnss_vel_model(x, lay, prm, z, y, Hc, hcols, R)
    if kind == MEAS_BARO:
        return baro_model(x, lay, prm, z, y, Hc, hcols, R)
    return mag_model(x, lay, prm, z, y, Hc, hcols, R)


@njit(cache=True)
def _gain(P, v, Hc, hcols, nh, r, m, s, dx, S, G, HP, w, sdiag):
    """dx = K v with K = s P H'ᵀ (s H' P H'ᵀ + R)⁻¹ (compact H'); returns vᵀ S⁻¹ v, NaN on failure.
    ``sdiag`` gets diag(S); ``G`` is scratch (s H' P H'ᵀ, see update.innovation_cov)."""
    n = P.shape[0]
    zero = P.dtype.type(0.0)
    innovation_cov(P, Hc, hcols, nh, r, m, s, HP, G, S)
    for i in range(m):
        sdiag[i] = S[i, i]
    if not cholesky_inplace(S, m):
        return P.dtype.type(np.nan)
    nis = innovation_nis(S, m, v, w)
    ok = np.isfinite(nis)
    for j in range(n):
        a = zero
        for i in range(m):
            a += HP[i, j] * w[i]
        dx[j] = s * a
        if not np.isfinite(dx[j]):
            ok = False
    return nis if ok else P.dtype.type(np.nan)


@njit(cache=True)
def _minus(x, xb, lay, d):
    """d = x ⊟ x̄ (attitude Log(q̄⁻¹ ⊗ q), other blocks differences); returns d_θ."""
    ia, ea = lay[2 * BLK_ATT], lay[2 * BLK_ATT + 1]
    w, a, b, c = quat_mul_s(xb[ia], -xb[ia + 1], -xb[ia + 2], -xb[ia + 3], x[ia], x[ia + 1], x[ia + 2], x[ia + 3])
    p0, p1, p2 = quat_log_s(x, w, a, b, c)
    d[ea], d[ea + 1], d[ea + 2] = p0, p1, p2
    for blk in range(1, BLK_COMP):
        ix, ie = lay[2 * blk], lay[2 * blk + 1]
        if ix < 0:
            continue
        nb = 1 if blk == BLK_BAROB else 3
        for k in range(nb):
            d[ie + k] = x[ix + k] - xb[ix + k]
    return p0, p1, p2


@njit(cache=True)
def _jr(like, p0, p1, p2):
    """J_r(φ) = I − (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×² as a row-major 9-tuple (= A⁻¹)."""
    T = like.dtype.type
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    if th2 < T(1e-2):
        a = T(0.5) - th2 * (T(1.0 / 24.0) - th2 * T(1.0 / 720.0))
        b = T(1.0 / 6.0) - th2 * (T(1.0 / 120.0) - th2 * T(1.0 / 5040.0))
    else:
        th = np.sqrt(th2)
        sh = np.sin(T(0.5) * th)
        a = T(2.0) * sh * sh / th2
        b = (th - np.sin(th)) / (th2 * th)
    # [φ]×² = φφᵀ − θ² I
    return (T(1.0) + b * (p0 * p0 - th2), a * p2 + b * p0 * p1, -a * p1 + b * p0 * p2,
            -a * p2 + b * p1 * p0, T(1.0) + b * (p1 * p1 - th2), a * p0 + b * p1 * p2,
            a * p1 + b * p2 * p0, -a * p0 + b * p2 * p1, T(1.0) + b * (p2 * p2 - th2))


@njit(cache=True)
def _relinearise(Hc, hcols, nh, m, ea, J, y, d, v):
    """H' = H A⁻¹ (attitude columns times J_r) in place and v = y + H' d."""
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = J
    c0 = -1
    for c in range(nh):
        if hcols[c] == ea:
            c0 = c
    for i in range(m):
        if c0 >= 0:
            h0, h1, h2 = Hc[i, c0], Hc[i, c0 + 1], Hc[i, c0 + 2]
            Hc[i, c0] = h0 * j00 + h1 * j10 + h2 * j20
            Hc[i, c0 + 1] = h0 * j01 + h1 * j11 + h2 * j21
            Hc[i, c0 + 2] = h0 * j02 + h1 * j12 + h2 * j22
        a = y[i]
        for c in range(nh):
            a += Hc[i, c] * d[hcols[c]]
        v[i] = a


@njit(cache=True)
def _step(d, dx, s, n, ea, J, uu, dl):
    """uu = −s·d + dx (u of the module docstring), dl = A⁻¹ uu; returns max|dl|."""
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = J
    big = d.dtype.type(0.0)
    for i in range(n):
        uu[i] = dx[i] - s * d[i]
        dl[i] = uu[i]
    u0, u1, u2 = uu[ea], uu[ea + 1], uu[ea + 2]
    dl[ea] = j00 * u0 + j01 * u1 + j02 * u2
    dl[ea + 1] = j10 * u0 + j11 * u1 + j12 * u2
    dl[ea + 2] = j20 * u0 + j21 * u1 + j22 * u2
    finite = True
    for i in range(n):
        a = abs(dl[i])
        if a > big:
            big = a
        if not np.isfinite(a):
            finite = False
    return big if finite else d.dtype.type(np.nan)


@njit(cache=True)
def _transform_att(P, ea, J):
    """P ← A⁻¹ P A⁻ᵀ with A⁻¹ = blockdiag(J, I) (attitude rows, then columns)."""
    j00, j01, j02, j10, j11, j12, j20, j21, j22 = J
    n = P.shape[0]
    for j in range(n):
        a0, a1, a2 = P[ea, j], P[ea + 1, j], P[ea + 2, j]
        P[ea, j] = j00 * a0 + j01 * a1 + j02 * a2
        P[ea + 1, j] = j10 * a0 + j11 * a1 + j12 * a2
        P[ea + 2, j] = j20 * a0 + j21 * a1 + j22 * a2
    for i in range(n):
        a0, a1, a2 = P[i, ea], P[i, ea + 1], P[i, ea + 2]
        P[i, ea] = j00 * a0 + j01 * a1 + j02 * a2
        P[i, ea + 1] = j10 * a0 + j11 * a1 + j12 * a2
        P[i, ea + 2] = j20 * a0 + j21 * a1 + j22 * a2


@njit(cache=True)
def _prior_norm2(L, n, e, tmp):
    """|e|²_{P⁻¹} = |L⁻¹ e|² with P = L Lᵀ."""
    s = e.dtype.type(0.0)
    for i in range(n):
        a = e[i]
        for k in range(i):
            a -= L[i, k] * tmp[k]
        tmp[i] = a / L[i, i]
        s += tmp[i] * tmp[i]
    return s


@njit(cache=True)
def _meas_norm2(y, r, m):
    s = y.dtype.type(0.0)
    for i in range(m):
        s += y[i] * y[i] / r[i]
    return s


@njit(cache=True)
def _lin_cost(L, n, d, uu, y, Hc, hcols, nh, r, m, e, tmp):
    """L(u) = ½|d + u|²_{P⁻¹} + ½|y − H'u|²_{R⁻¹}, the cost of the linearised problem (scratch e, tmp)."""
    half = d.dtype.type(0.5)
    for i in range(n):
        e[i] = d[i] + uu[i]
    s = _prior_norm2(L, n, e, tmp)
    q = d.dtype.type(0.0)
    for i in range(m):
        a = y[i]
        for c in range(nh):
            a -= Hc[i, c] * uu[hcols[c]]
        q += a * a / r[i]
    return half * (s + q)


# --------------------------------------------------------------------------------------------
# the iterated fusion
# --------------------------------------------------------------------------------------------
@njit(cache=True, inline="always")   # thin: one compiled level fewer (eskf.kernels WORK_ROWS)
def fuse_plain(x, P, prm, lay, st, hcols, kind, t_us, z, r, gate, var_min, var_max,
               HP, Kt, Bt, S, G, Hc, R, u, y, dx):
    """The ESKF's single-step fusion of measurement ``kind`` (0–3: GNSS position / velocity, baro,
    mag): model, the shared ``kalman_update``, injection with the reset on success, the step
    counted (n_iter = 1); returns the FUSE_* code. Used by eskf.kernels.fuse_one and as the
    fallback of ``iekf_fuse``; work arrays as ``kalman_update``'s, dx (n) gets K y."""
    m, nh = _model(kind, x, lay, prm, z, y, Hc, hcols, R)
    code = kalman_update(P, y, Hc, hcols, nh, r, m, gate, var_min, var_max, dx, S, G, HP, Kt, Bt, u, st, kind, t_us)
    if code == 0:
        inject(x, dx, P, lay)
        rec = st[kind]
        rec.n_iter = 1
        rec.iter_sum += 1
    return code


@njit(cache=True)
def iekf_fuse(x, P, prm, lay, st, iw, hcols, ihc, kind, t_us, z, r, gate, var_min, var_max,
              HP, Kt, Bt, S, G, Hc, R, u, y, dx):
    """Iterated fusion of one measurement (module docstring); returns the FUSE_* code.

    ``iw``: the iterated work rows (``it_rows(n)`` rows of width ≥ max(n, nx, 12)); ``ihc``: int
    scratch (≥ 12) for the trial iterate's Jacobian columns; the other work arrays are the plain
    update's.
    """
    n = P.shape[0]
    T = x.dtype.type
    zero = T(0.0)
    one = T(1.0)
    ea = lay[2 * BLK_ATT + 1]
    max_iter = int(prm[PRM_IEKF_MAX_ITER])
    mode = int(prm[PRM_IEKF_MODE])
    tol = prm[PRM_IEKF_TOL]
    xb, xt, d, dtr, uu, dl, pd, v = iw[R_XB], iw[R_XT], iw[R_D], iw[R_DT], iw[R_U], iw[R_DL], iw[R_PD], iw[R_V]
    y0, s0, yt = iw[R_Y0], iw[R_S0], iw[R_YT]
    Hct = iw[R_HCT:R_HCT + 6]
    L = iw[R_L:R_L + n]

    m, nh = _model(kind, x, lay, prm, z, y, Hc, hcols, R)
    nis0 = _gain(P, y, Hc, hcols, nh, r, m, one, dx, S, G, HP, u, s0)
    if not (nis0 / (gate * gate) <= one):
        # gate, not PD or non-finite at the prior: the plain update records the rejection
        return fuse_plain(x, P, prm, lay, st, hcols, kind, t_us, z, r, gate, var_min, var_max,
                          HP, Kt, Bt, S, G, Hc, R, u, y, dx)
    for i in range(m):
        y0[i] = y[i]
        v[i] = y[i]
    for k in range(x.shape[0]):
        xb[k] = x[k]
    for i in range(n):
        d[i] = zero
    J = (one, zero, zero, zero, one, zero, zero, zero, one)
    steps = 0                 # steps before the final one (accepted or rejected)
    moved = False             # x differs from x̄
    if mode != IEKF_GN:
        for i in range(n):
            for k in range(n):
                L[i, k] = P[i, k]
        if not cholesky_inplace(L, n):
            mode = IEKF_GN
    if mode == IEKF_GN:
        while steps + 1 < max_iter:
            if not (_step(d, dx, one, n, ea, J, uu, dl) >= tol):   # converged (NaN: stop too)
                break
            inject_nominal(x, dl, one, lay)
            moved = True
            steps += 1
            m, nh = _model(kind, x, lay, prm, z, y, Hc, hcols, R)
            p0, p1, p2 = _minus(x, xb, lay, d)
            J = _jr(x, p0, p1, p2)
            _relinearise(Hc, hcols, nh, m, ea, J, y, d, v)
            if not np.isfinite(_gain(P, v, Hc, hcols, nh, r, m, one, dx, S, G, HP, u, yt)):
                for k in range(x.shape[0]):
                    x[k] = xb[k]
                return fuse_plain(x, P, prm, lay, st, hcols, kind, t_us, z, r, gate, var_min, var_max,
                                  HP, Kt, Bt, S, G, Hc, R, u, y, dx)
    else:
        half = T(0.5)
        Jc = half * _meas_norm2(y, r, m)          # J(x̄): d = 0
        lam = prm[PRM_IEKF_LM_TAU]
        nu = T(2.0)
        for i in range(n):
            pd[i] = zero                          # P⁻¹ d
        while steps + 1 < max_iter:
            if mode == IEKF_LM:
                s = one / (one + lam)
                for i in range(m):                # v_λ = y + s H' d (in the trial row, free here)
                    xt[i] = y[i] + s * (v[i] - y[i])
                if not np.isfinite(_gain(P, xt, Hc, hcols, nh, r, m, s, dx, S, G, HP, u, yt)):
                    break
            else:
                s = one
            big = _step(d, dx, s, n, ea, J, uu, dl)
            if not (big >= tol):
                break
            if mode == IEKF_LM:
                pred = Jc - _lin_cost(L, n, d, uu, y, Hc, hcols, nh, r, m, dtr, pd)
                slope = zero
            else:
                slope = zero                      # gᵀδ = (P⁻¹d)ᵀ u − yᵀ R⁻¹ H' u
                for i in range(n):
                    slope += pd[i] * uu[i]
                for i in range(m):
                    a = zero
                    for c in range(nh):
                        a += Hc[i, c] * uu[hcols[c]]
                    slope -= y[i] * a / r[i]
                if not (slope < zero):
                    break
                pred = zero
            alpha = one
            accepted = False
            halvings = 0
            Jt = zero
            mt, nht = m, nh
            while True:
                for k in range(x.shape[0]):
                    xt[k] = x[k]
                inject_nominal(xt, dl, alpha, lay)
                mt, nht = _model(kind, xt, lay, prm, z, yt, Hct, ihc, R)
                _minus(xt, xb, lay, dtr)
                Jt = half * (_prior_norm2(L, n, dtr, uu) + _meas_norm2(yt, r, mt))
                if mode == IEKF_LM:
                    rho = (Jc - Jt) / pred if (np.isfinite(Jt) and pred > zero) else T(-1.0)
                    accepted = rho > zero
                    if accepted:
                        t3 = T(2.0) * rho - one
                        f = one - t3 * t3 * t3
                        lam = lam * (f if f > T(1.0 / 3.0) else T(1.0 / 3.0))
                        nu = T(2.0)
                    else:
                        lam = lam * nu
                        nu = T(2.0) * nu
                    break
                if Jt <= Jc + T(ARMIJO_C1) * alpha * slope:
                    accepted = True
                    break
                halvings += 1
                if halvings >= MAX_HALVINGS:
                    break
                alpha = half * alpha
            steps += 1
            if mode == IEKF_ARMIJO and not accepted:
                break
            if not accepted:
                continue
            # the trial becomes the iterate, linearised there
            moved = True
            accept_trial(x, xt, y, yt, Hc, Hct, mt, nht)
            for c in range(nht):
                hcols[c] = ihc[c]
            m, nh = mt, nht
            p0, p1, p2 = _minus(x, xb, lay, d)
            Jc = Jt
            J = _jr(x, p0, p1, p2)
            _relinearise(Hc, hcols, nh, m, ea, J, y, d, v)
            if mode == IEKF_ARMIJO:
                for i in range(n):
                    pd[i] = d[i]
                cholesky_solve(L, n, pd)
                if not np.isfinite(_gain(P, v, Hc, hcols, nh, r, m, one, dx, S, G, HP, u, yt)):
                    break
            if not (alpha * big >= tol):
                break
    # final Gauss-Newton step at the last iterate: Joseph form through the shared update
    code = kalman_update(P, v, Hc, hcols, nh, r, m, gate if not moved else T(np.inf), var_min, var_max,
                         dx, S, G, HP, Kt, Bt, u, st, kind, t_us)
    rec = st[kind]
    nis_f = zero
    if moved:
        # the record describes the prior (first iterate), as the plain update's does
        for i in range(m):
            rec.innov[i] = y0[i]
            rec.innov_var[i] = s0[i]
        nis_f = rec.nis
        rec.nis = nis0
        rec.test_ratio = nis0 / (gate * gate)
    if code != 0:
        for k in range(x.shape[0]):
            x[k] = xb[k]
        rec.n_iter = steps + 1
        return code
    if moved:
        rec.nis_sum += nis0 - nis_f
        _step(d, dx, one, n, ea, J, uu, dl)
        _transform_att(P, ea, J)
        inject(x, dl, P, lay)
    else:
        inject(x, dx, P, lay)
    rec.n_iter = steps + 1
    rec.iter_sum += steps + 1
    return code
