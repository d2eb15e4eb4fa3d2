"""The linear references of issue 19: KF, information filter, UKF, CKF and SR-UKF against FilterPy.

Every comparison is a relative error (max |ours − theirs| / max |theirs|) over the whole run of a
4-state constant-velocity system (tests/reference_systems.py); deterministic filters must agree to
1e-10 in float64. Each "mutant" test shows that the same comparison fails for a slightly wrong filter.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import (
    CubatureKalmanFilter,
    InformationFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    SquareRootKalmanFilter,
    UnscentedKalmanFilter,
)
from reference_systems import constant_velocity_2d, rel_err

from estimator.reference.information import info_from_moments, info_predict, info_update, moments_from_info
from estimator.reference.kf import kf_filter, kf_predict, kf_update
from estimator.reference.sigma_points import (
    PointSet,
    cubature_points,
    merwe_points,
    sigma_points,
    unscented_transform,
)
from estimator.reference.srukf import FactorError, cholupdate, srukf_predict, srukf_update
from estimator.reference.ukf import ukf_predict, ukf_update

TOL = 1e-10
SYS = constant_velocity_2d()


def _fx(x):
    return SYS.F @ x


def _hx(x):
    return SYS.H @ x


def run_ukf(ps: PointSet, Q=SYS.Q, reuse_points=False):
    x, P = SYS.x0, SYS.P0
    xs, Ps = [], []
    for z in SYS.zs:
        x, P, Y = ukf_predict(x, P, _fx, Q, ps)
        x, P, _ = ukf_update(x, P, z, _hx, SYS.R, ps, points=Y if reuse_points else None)
        xs.append(x)
        Ps.append(P)
    return np.array(xs), np.array(Ps)


def run_srukf(ps: PointSet, form="joseph", dtype=np.float64):
    x, L = SYS.x0.astype(dtype), np.linalg.cholesky(SYS.P0).astype(dtype)
    LQ, LR = np.linalg.cholesky(SYS.Q).astype(dtype), np.linalg.cholesky(SYS.R).astype(dtype)
    xs, Ps = [], []
    for z in SYS.zs:
        x, L = srukf_predict(x, L, _fx, LQ, ps)
        x, L, _ = srukf_update(x, L, z.astype(dtype), _hx, LR, ps, form=form)
        xs.append(x)
        Ps.append(L @ L.T)
    return np.array(xs), np.array(Ps)


def filterpy_kf():
    kf = KalmanFilter(4, 2)
    kf.F, kf.H, kf.Q, kf.R = SYS.F, SYS.H, SYS.Q, SYS.R
    kf.x, kf.P = SYS.x0.copy(), SYS.P0.copy()
    xs, Ps, _, _ = kf.batch_filter(SYS.zs)
    return xs, Ps


def filterpy_ukf(alpha, beta, kappa):
    pts = MerweScaledSigmaPoints(4, alpha, beta, kappa)
    u = UnscentedKalmanFilter(4, 2, 0.1, _hx, lambda x, dt: _fx(x), pts)
    u.x, u.P, u.Q, u.R = SYS.x0.copy(), SYS.P0.copy(), SYS.Q, SYS.R
    xs, Ps = [], []
    for z in SYS.zs:
        u.predict()
        u.update(z)
        xs.append(u.x.copy())
        Ps.append(u.P.copy())
    return np.array(xs), np.array(Ps)


def filterpy_ckf(Q):
    # FilterPy 2.0's CKF needs x and z as columns: with a flat x its update broadcasts to (n, n)
    c = CubatureKalmanFilter(4, 2, 0.1, _hx, lambda x, dt: _fx(x))
    c.x, c.P, c.Q, c.R = SYS.x0.reshape(4, 1).copy(), SYS.P0.copy(), Q, SYS.R
    xs, Ps = [], []
    for z in SYS.zs:
        c.predict()
        c.update(z.reshape(2, 1))
        xs.append(c.x.ravel().copy())
        Ps.append(c.P.copy())
    return np.array(xs), np.array(Ps)


KF_XS, KF_PS, _, _ = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R)


def test_kf_matches_filterpy_kalman_filter():
    fx, fP = filterpy_kf()
    assert rel_err(KF_XS, fx) < TOL and rel_err(KF_PS, fP) < TOL


def test_kf_short_form_equals_joseph_in_float64_and_a_wrong_gain_fails():
    x, P = kf_predict(SYS.x0, SYS.P0, SYS.F, SYS.Q)
    _, Pj, K = kf_update(x, P, SYS.zs[0], SYS.H, SYS.R)
    _, Ps, _ = kf_update(x, P, SYS.zs[0], SYS.H, SYS.R, joseph=False)
    assert rel_err(Ps, Pj) < TOL
    # the Joseph form is valid for any gain, the short form only for the optimal one
    K2 = 1.01 * K
    I_KH = np.eye(4) - K2 @ SYS.H
    assert rel_err(I_KH @ P, I_KH @ P @ I_KH.T + K2 @ SYS.R @ K2.T) > 1e-6


def test_information_filter_matches_filterpy():
    # FilterPy 2.0's log-likelihood uses the n×n information matrix as the m×m S and raises
    inf = InformationFilter(4, 2, compute_log_likelihood=False)
    inf.F, inf.H, inf.Q = SYS.F, SYS.H, SYS.Q
    inf.R_inv = np.linalg.inv(SYS.R)
    inf.x, inf.P_inv = SYS.x0.reshape(4, 1).copy(), np.linalg.inv(SYS.P0)
    y, Y = info_from_moments(SYS.x0, SYS.P0)
    ours_x, ours_P, fp_x, fp_P = [], [], [], []
    for z in SYS.zs:
        inf.predict()
        inf.update(z.reshape(2, 1))
        fp_x.append(inf.x.ravel().copy())
        fp_P.append(np.linalg.inv(inf.P_inv))
        y, Y = info_predict(y, Y, SYS.F, SYS.Q)
        y, Y = info_update(y, Y, z, SYS.H, SYS.R)
        x, P = moments_from_info(y, Y)
        ours_x.append(x)
        ours_P.append(P)
    assert rel_err(ours_x, fp_x) < TOL and rel_err(ours_P, fp_P) < TOL
    assert rel_err(ours_x, KF_XS) < TOL and rel_err(ours_P, KF_PS) < TOL


def test_information_filter_starts_from_no_information():
    """Y = 0 (infinite prior variance) is a valid start; two position fixes then pin position."""
    y, Y = np.zeros(4), np.zeros((4, 4))
    y, Y = info_predict(y, Y, SYS.F, SYS.Q)
    assert not Y.any()
    for z in SYS.zs[:3]:
        y, Y = info_update(y, Y, z, SYS.H, SYS.R)
        y, Y = info_predict(y, Y, SYS.F, SYS.Q)
    assert np.linalg.eigvalsh(Y).min() > 0.0


@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0), (1e-3, 2.0, 0.0)])
def test_ukf_matches_filterpy_ukf(alpha, beta, kappa):
    xs, Ps = run_ukf(merwe_points(4, alpha, beta, kappa))
    fx, fP = filterpy_ukf(alpha, beta, kappa)
    tol = TOL if alpha > 0.1 else 1e-7          # α = 1e-3: Wm₀ ≈ −1.3e6, so rounding grows by ~1e6
    assert rel_err(xs, fx) < tol and rel_err(Ps, fP) < tol
    assert rel_err(xs, KF_XS) < tol and rel_err(Ps, KF_PS) < tol


def test_ukf_with_a_wrong_spread_fails_the_comparison():
    ps = merwe_points(4, 0.5, 2.0, 1.0)
    bad = PointSet(ps.n, ps.Wm, ps.Wc, ps.c * (1 + 1e-6), True, ps.alpha, ps.beta)
    xs, Ps = run_ukf(bad)
    assert rel_err(Ps, KF_PS) > 100 * TOL


def test_ckf_matches_filterpy_cubature_kalman_filter_without_process_noise():
    Q0 = np.zeros((4, 4))
    xs, Ps = run_ukf(cubature_points(4), Q=Q0)
    fx, fP = filterpy_ckf(Q0)
    assert rel_err(xs, fx) < TOL and rel_err(Ps, fP) < TOL


def test_filterpy_ckf_reuses_the_propagated_points_so_it_leaves_q_out_of_the_update():
    """FilterPy 2.0's CKF update uses the propagated points, whose spread lacks Q.

    Ours draws fresh points (as the CKF paper does) and equals the KF; with ``points=`` reused it
    reproduces FilterPy to rounding, which pins down what FilterPy computes.
    """
    cp = cubature_points(4)
    xs, Ps = run_ukf(cp)
    assert rel_err(xs, KF_XS) < TOL and rel_err(Ps, KF_PS) < TOL
    fx, fP = filterpy_ckf(SYS.Q)
    xr, Pr = run_ukf(cp, reuse_points=True)
    assert rel_err(xr, fx) < TOL and rel_err(Pr, fP) < TOL
    assert rel_err(fx, KF_XS) > 1e-6            # the difference is real, not rounding


def test_ckf_equals_ukf_with_alpha_1_beta_0_kappa_0_to_rounding():
    xc, Pc = run_ukf(cubature_points(4))
    xu, Pu = run_ukf(merwe_points(4, 1.0, 0.0, 0.0))
    assert rel_err(xc, xu) < 1e-13 and rel_err(Pc, Pu) < 1e-13
    # and on a nonlinear map, where the central point would matter if it had weight
    x, P = np.array([0.3, -0.2, 0.1]), np.diag([0.5, 0.2, 0.3])

    def g(p):
        return np.array([np.sin(p[0]) * p[1], p[2] ** 2, np.exp(0.3 * p[0])])

    yc, Sc = unscented_transform(cubature_points(3), np.array([g(p) for p in sigma_points(cubature_points(3), x, P)]))
    mu = merwe_points(3, 1.0, 0.0, 0.0)
    yu, Su = unscented_transform(mu, np.array([g(p) for p in sigma_points(mu, x, P)]))
    assert rel_err(yc, yu) < 1e-13 and rel_err(Sc, Su) < 1e-13


def test_negative_central_weight_central_form_keeps_the_covariance_psd():
    """Julier's κ = 3 − n with n = 5 gives Wc₀ = −2/3: the standard form goes indefinite on |x|².

    Points at ±√3 eᵢ: Y₀ = 0, the others 3, ȳ = 5, standard P = −2/3·25 + 10/6·4 = −10. The central
    form (about Y₀, dropping the (β − α²) e eᵀ term since β − α² = −1 < 0) gives 10/6·9 = 15.
    """
    ps = merwe_points(5, 1.0, 0.0, -2.0)
    assert ps.Wc[0] < 0
    X = sigma_points(ps, np.zeros(5), np.eye(5))
    Y = np.array([[p @ p] for p in X])
    _, P_std = unscented_transform(ps, Y, central_form=False)
    _, P_c = unscented_transform(ps, Y)                 # auto: central because Wc₀ < 0
    assert P_std[0, 0] == pytest.approx(-10.0) and P_c[0, 0] == pytest.approx(15.0)
    # on a linear map the two forms agree (e = 0): the fix changes nothing where it is not needed
    Yl = X @ np.arange(1.0, 16.0).reshape(5, 3)
    assert rel_err(unscented_transform(ps, Yl)[1], unscented_transform(ps, Yl, central_form=False)[1]) < 1e-13


def test_central_form_equals_standard_when_beta_at_least_alpha_squared():
    ps = merwe_points(3, 0.5, 2.0, 0.0)                 # Wc₀ > 0 but Wm₀ < 0
    X = sigma_points(ps, np.array([0.2, 0.1, -0.3]), np.diag([0.4, 0.3, 0.2]))
    Y = np.array([[np.sin(p[0]) + p[1] ** 2, p[2] * p[0]] for p in X])
    assert rel_err(unscented_transform(ps, Y, central_form=True)[1],
                   unscented_transform(ps, Y, central_form=False)[1]) < 1e-12


@pytest.mark.parametrize("form", ["joseph", "downdate"])
def test_srukf_equals_the_ukf_and_the_kf(form):
    ps = merwe_points(4, 0.5, 2.0, 1.0)
    xs, Ps = run_srukf(ps, form)
    xu, Pu = run_ukf(ps)
    assert rel_err(xs, xu) < TOL and rel_err(Ps, Pu) < TOL
    assert rel_err(xs, KF_XS) < TOL and rel_err(Ps, KF_PS) < TOL


def test_srukf_matches_filterpy_square_root_kalman_filter():
    sr = SquareRootKalmanFilter(4, 2)
    sr.F, sr.H, sr.Q, sr.R = SYS.F, SYS.H, SYS.Q, SYS.R
    sr.x, sr.P = SYS.x0.reshape(4, 1).copy(), SYS.P0.copy()
    fx, fP = [], []
    for z in SYS.zs:
        sr.predict()
        sr.update(z.reshape(2, 1))
        fx.append(sr.x.ravel().copy())
        fP.append(sr.P.copy())
    xs, Ps = run_srukf(merwe_points(4))
    assert rel_err(xs, fx) < TOL and rel_err(Ps, fP) < TOL


def test_cholupdate_update_and_downdate():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    v = rng.normal(size=5)
    L = np.linalg.cholesky(P)
    assert rel_err(cholupdate(L, v, 0.7) @ cholupdate(L, v, 0.7).T, P + 0.7 * np.outer(v, v)) < 1e-13
    Pd = P - 0.3 * np.outer(v, v) / (v @ np.linalg.solve(P, v))   # stays PD
    Ld = cholupdate(L, v / np.sqrt(v @ np.linalg.solve(P, v)), -0.3)
    assert rel_err(Ld @ Ld.T, Pd) < 1e-12
    with pytest.raises(FactorError):                          # P − 2 v vᵀ/(vᵀP⁻¹v) is indefinite
        cholupdate(L, v / np.sqrt(v @ np.linalg.solve(P, v)), -2.0)


# --- float32 stress case: a static pair of states, their sum measured very precisely ---------------
# x = [a, b] constant, Q = 1e-10 I, z = a + b with R = 1e-6, P0 = I: the variance along (1, 1) falls
# like R / 2k while along (1, −1) it stays ≈ 0.5, so P's condition number passes 1/eps(float32)
# within a few dozen steps. The factor's condition number is only its square root.
F32 = np.float32
ST_F, ST_H = np.eye(2), np.array([[1.0, 1.0]])
ST_Q, ST_R = 1e-10 * np.eye(2), np.array([[1e-6]])
ST_T = 1000
ST_ZS = 1.0 + 1e-3 * np.random.default_rng(0).normal(size=(ST_T, 1))


def _stress_ukf(dtype):
    """(step, min eigenvalue of P) where the plain UKF's P fails (its Cholesky raises or an eigenvalue
    is ≤ 0); ``(None, P)`` if it never does."""
    ps = merwe_points(2)
    F, H = ST_F.astype(dtype), ST_H.astype(dtype)
    x, P = np.zeros(2, dtype), np.eye(2, dtype=dtype)
    Q, R = ST_Q.astype(dtype), ST_R.astype(dtype)
    for k in range(ST_T):
        try:
            x, P, _ = ukf_predict(x, P, lambda p: F @ p, Q, ps)
            x, P, _ = ukf_update(x, P, ST_ZS[k].astype(dtype), lambda p: H @ p, R, ps)
        except np.linalg.LinAlgError:              # Cholesky of P for the sigma points failed
            return k, np.linalg.eigvalsh(P.astype(np.float64)).min()
        lam = np.linalg.eigvalsh(P.astype(np.float64)).min()
        if lam <= 0.0:
            return k, lam
    return None, P


def _stress_srukf(dtype, form):
    ps = merwe_points(2)
    F, H = ST_F.astype(dtype), ST_H.astype(dtype)
    x, L = np.zeros(2, dtype), np.eye(2, dtype=dtype)
    LQ, LR = np.linalg.cholesky(ST_Q).astype(dtype), np.linalg.cholesky(ST_R).astype(dtype)
    for k in range(ST_T):
        x, L = srukf_predict(x, L, lambda p: F @ p, LQ, ps)
        x, L, _ = srukf_update(x, L, ST_ZS[k].astype(dtype), lambda p: H @ p, LR, ps, form=form)
    return x, L


def test_float32_plain_ukf_loses_positive_definiteness_on_the_stress_case():
    step, lam = _stress_ukf(F32)
    assert step is not None and step < 200 and lam <= 0.0
    step64, P64 = _stress_ukf(np.float64)           # the same case is fine in float64
    assert step64 is None and np.linalg.eigvalsh(P64).min() > 0.0


@pytest.mark.parametrize("form", ["joseph", "downdate"])
def test_float32_srukf_keeps_a_valid_factor_on_the_stress_case(form):
    x, L = _stress_srukf(F32, form)
    assert L.dtype == F32 and x.dtype == F32
    assert np.all(np.diag(L) > 0.0) and np.allclose(L, np.tril(L))
    L64 = L.astype(np.float64)
    P32 = L64 @ L64.T
    assert np.linalg.eigvalsh(P32).min() > 0.0
    # and it is the right covariance: against the float64 KF, both eigenvalues within 1 %
    x64, P64 = np.zeros(2), np.eye(2)
    for z in ST_ZS:
        x64, P64 = kf_predict(x64, P64, ST_F, ST_Q)
        x64, P64, _ = kf_update(x64, P64, z, ST_H, ST_R)
    e32, e64 = np.linalg.eigvalsh(P32), np.linalg.eigvalsh(P64)
    assert np.all(np.abs(e32 / e64 - 1.0) < 0.01), (e32, e64)
    assert np.abs(x.astype(np.float64) @ [1, 1] - x64 @ [1, 1]) < 3 * np.sqrt(2 * e64[0])



def test_information_and_srukf_comparisons_reject_common_mistakes():
    """The 1e-10 comparisons above can fail: an information predict that drops Q, and an SR-UKF given
    Q and R themselves instead of their Cholesky factors, are both far outside it."""
    y, Y = info_from_moments(SYS.x0, SYS.P0)
    xs = []
    for z in SYS.zs:
        y, Y = info_predict(y, Y, SYS.F, 1e-9 * np.eye(4))
        y, Y = info_update(y, Y, z, SYS.H, SYS.R)
        xs.append(moments_from_info(y, Y)[0])
    assert rel_err(xs, KF_XS) > 1e-3
    ps = merwe_points(4)
    x, L = SYS.x0, np.linalg.cholesky(SYS.P0)
    Ps = []
    for z in SYS.zs:
        x, L = srukf_predict(x, L, _fx, SYS.Q, ps)
        x, L, _ = srukf_update(x, L, z, _hx, SYS.R, ps)
        Ps.append(L @ L.T)
    assert rel_err(Ps, KF_PS) > 1e-3


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-13), (np.float32, 1e-5)])
def test_compiled_cholupdate_matches_the_numpy_one(dtype, tol):
    from estimator.reference.chol_kernels import cholupdate_into

    rng = np.random.default_rng(6)
    A = rng.normal(size=(6, 6))
    L = np.linalg.cholesky(A @ A.T + np.eye(6))
    v = rng.normal(size=6)
    for sign, w in ((1, 1.0), (-1, 0.2 / (v @ np.linalg.solve(L @ L.T, v)))):
        Lk, vk = L.astype(dtype), (v * np.sqrt(w)).astype(dtype)
        assert cholupdate_into(Lk, vk, sign)
        assert Lk.dtype == dtype and rel_err(Lk, cholupdate(L, v, sign * w)) < tol
    Lk, vk = L.astype(dtype), (3.0 * v / np.sqrt(v @ np.linalg.solve(L @ L.T, v))).astype(dtype)
    assert not cholupdate_into(Lk, vk, -1)          # L Lᵀ − 9 v vᵀ/(vᵀ P⁻¹ v) is indefinite
