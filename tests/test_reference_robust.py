"""H∞ (Simon's form) against FilterPy's HInfinityFilter, and the UD filter against the Joseph KF (issue 20)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from reference_systems import constant_velocity_2d, rel_err, simulate

from estimator.reference.hinf import HInfinityConditionError, hinf_step
from estimator.reference.kf import kf_filter, kf_predict, kf_update
from estimator.reference.ud import bierman_update, ud_factor, ud_predict, ud_to_cov

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    from filterpy.hinfinity import HInfinityFilter

TOL = 1e-10
SYS = constant_velocity_2d()


def filterpy_hinf(F, H, Q, R, S_bar, theta, x0, P0):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)   # "This code is likely incorrect"
        f = HInfinityFilter(F.shape[0], H.shape[0], 0, gamma=theta)   # FilterPy's gamma is θ
    f.F, f.H, f.Q, f.W = F, H, S_bar, Q                        # its Q is S̄, its W the process noise
    f.V = R
    f.x, f.P = x0.reshape(-1, 1).copy(), P0.copy()
    return f


def test_hinf_matches_filterpy_on_a_random_walk_system():
    """With F = I FilterPy's update-then-predict is Simon's recursion, so whole runs must agree."""
    F = np.eye(2)
    H = np.array([[1.0, 0.5], [0.0, 1.0]])
    Q, R = np.diag([0.01, 0.02]), np.diag([0.3, 0.2])
    s = simulate(F, H, Q, R, np.zeros(2), np.eye(2), 60, seed=11)
    S_bar, theta = np.eye(2), 0.2
    f = filterpy_hinf(F, H, Q, R, S_bar, theta, s.x0, s.P0)
    x, P = s.x0, s.P0
    ours_x, ours_P, fp_x, fp_P = [], [], [], []
    for z in s.zs:
        x, P, _ = hinf_step(x, P, z, F, H, Q, R, S_bar, theta)
        f.update(z.reshape(-1, 1))
        f.predict()
        ours_x.append(x)
        ours_P.append(P)
        fp_x.append(f.x.ravel().copy())
        fp_P.append(f.P.copy())
    assert rel_err(ours_x, fp_x) < TOL and rel_err(ours_P, fp_P) < TOL


def test_hinf_gain_and_covariance_match_filterpy_step_by_step_for_a_general_f():
    """For F ≠ I FilterPy's x is not Simon's (its update adds F K y to x, then predict applies F),
    but its gain F K (seen in how far x moves) and its P recursion are: checked from our own (x̂ₖ, Pₖ) at every step."""
    S_bar, theta = 0.5 * np.eye(4), 0.05
    x, P = SYS.x0, SYS.P0
    for z in SYS.zs:
        f = filterpy_hinf(SYS.F, SYS.H, SYS.Q, SYS.R, S_bar, theta, x, P)
        x_next, P_next, K = hinf_step(x, P, z, SYS.F, SYS.H, SYS.Q, SYS.R, S_bar, theta)
        f.update(z.reshape(-1, 1))
        assert rel_err(P_next, f.P) < TOL
        # FilterPy keeps its gain local (f.K stays 0); its x moved by exactly our F K y
        assert rel_err(f.x.ravel() - x, SYS.F @ K @ (z - SYS.H @ x)) < TOL
        x, P = x_next, P_next


def test_hinf_with_theta_zero_is_the_kalman_filter():
    xs, Ps, xs_prior, Ps_prior = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R)
    x, P = xs_prior[0], Ps_prior[0]
    for k in range(len(SYS.zs) - 1):
        x, P, _ = hinf_step(x, P, SYS.zs[k], SYS.F, SYS.H, SYS.Q, SYS.R, np.eye(4), 0.0)
        assert rel_err(x, xs_prior[k + 1]) < TOL and rel_err(P, Ps_prior[k + 1]) < TOL


def test_hinf_is_more_cautious_than_the_kf_and_refuses_a_gamma_too_small():
    _, _, xs_prior, Ps_prior = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R)
    x, P = xs_prior[0], Ps_prior[0]
    for k in range(20):
        x, P, _ = hinf_step(x, P, SYS.zs[k], SYS.F, SYS.H, SYS.Q, SYS.R, np.eye(4), 0.1)
    assert np.linalg.eigvalsh(P - Ps_prior[20]).min() > 0.0        # θ > 0 inflates P
    assert rel_err(x, xs_prior[20]) > 1e-6
    with pytest.raises(HInfinityConditionError):
        hinf_step(SYS.x0, SYS.P0, SYS.zs[0], SYS.F, SYS.H, SYS.Q, SYS.R, np.eye(4), 10.0)


# --- UD --------------------------------------------------------------------------------------------
def run_ud(R, dtype=np.float64, zs=SYS.zs, F=SYS.F, H=SYS.H, Q=SYS.Q, x0=SYS.x0, P0=SYS.P0):
    x = x0.astype(dtype)
    U, d = ud_factor(P0.astype(dtype))
    xs, Ps = [], []
    for z in zs:
        x, U, d = ud_predict(x, U, d, F.astype(dtype), Q.astype(dtype))
        x, U, d = bierman_update(x, U, d, z.astype(dtype), H.astype(dtype), R.astype(dtype))
        xs.append(x)
        Ps.append(ud_to_cov(U, d))
    return np.array(xs), np.array(Ps), U, d


@pytest.mark.parametrize("R", [SYS.R, np.diag(np.diag(SYS.R))], ids=["correlated R", "diagonal R"])
def test_ud_equals_the_joseph_kf_in_float64(R):
    xs, Ps, _, _ = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, R)
    ux, uP, _, _ = run_ud(R)
    assert rel_err(ux, xs) < 1e-9 and rel_err(uP, Ps) < 1e-9
    bx, bP, _, _ = run_ud(R * (1 + 1e-6))                  # the comparison can tell a wrong R
    assert rel_err(bP, Ps) > 1e-8


def test_ud_factor_round_trip():
    A = np.random.default_rng(2).normal(size=(5, 5))
    P = A @ A.T + 0.1 * np.eye(5)
    U, d = ud_factor(P)
    assert np.allclose(np.diag(U), 1.0) and np.allclose(U, np.triu(U)) and np.all(d > 0)
    assert rel_err(ud_to_cov(U, d), P) < 1e-13


# float32 stress: x = [a, b] static, Q = 1e-10 I, z = a + b very precise, P0 = I, 2000 steps.
def _stress(r, T=2000):
    F, H, Q, R = np.eye(2), np.array([[1.0, 1.0]]), 1e-10 * np.eye(2), np.array([[r]])
    zs = 1.0 + np.sqrt(r) * np.random.default_rng(0).normal(size=(T, 1))
    return F, H, Q, R, zs


def _plain_float32(r, joseph):
    """(first step whose float32 P has min eigenvalue ≤ 0 or None, final min eigenvalue)."""
    F, H, Q, R, zs = (a.astype(np.float32) for a in _stress(r))
    x, P = np.zeros(2, np.float32), np.eye(2, dtype=np.float32)
    for k, z in enumerate(zs):
        x, P = kf_predict(x, P, F, Q)
        x, P, _ = kf_update(x, P, z, H, R, joseph=joseph)
        lam = np.linalg.eigvalsh(P.astype(np.float64)).min()
        if lam <= 0.0:
            return k, lam
    return None, lam


def _float64_truth(r):
    F, H, Q, R, zs = _stress(r)
    x, P = np.zeros(2), np.eye(2)
    for z in zs:
        x, P = kf_predict(x, P, F, Q)
        x, P, _ = kf_update(x, P, z, H, R)
    return np.linalg.eigvalsh(P)


@pytest.mark.parametrize("joseph", [False, True], ids=["short form", "Joseph form"])
def test_float32_plain_kf_loses_positive_definiteness_with_r_5e_8(joseph):
    step, lam = _plain_float32(5e-8, joseph)
    assert step is not None and lam <= 0.0


@pytest.mark.parametrize("r", [5e-8, 1e-6])
def test_float32_ud_keeps_p_positive_definite_and_right(r):
    F, H, Q, R, zs = _stress(r)
    _, _, U, d = run_ud(R, np.float32, zs, F, H, Q, np.zeros(2), np.eye(2))
    assert U.dtype == np.float32 and d.dtype == np.float32 and np.all(d > 0.0)
    lam = np.linalg.eigvalsh(ud_to_cov(U.astype(np.float64), d.astype(np.float64)))
    assert np.all(np.abs(lam / _float64_truth(r) - 1.0) < 1e-3), (lam, _float64_truth(r))


def test_float32_plain_kf_with_r_1e_6_stays_pd_but_its_small_variance_is_far_too_large():
    """The milder case: float32 rounding floors the plain P's small eigenvalue (≈ 1.2e-7 against a
    true 7.0e-9), so it stays 'positive definite' while being wrong by > 10×; the UD is within 0.1 %."""
    step, lam = _plain_float32(1e-6, joseph=False)
    assert step is None and lam > 10.0 * _float64_truth(1e-6)[0]


# --- the compiled UD kernels: the same filter, float32 and float64 from one source ------------------
def run_ud_kernels(R_diag, dtype, zs=SYS.zs, F=SYS.F, H=SYS.H, Q=SYS.Q, x0=SYS.x0, P0=SYS.P0):
    from estimator.reference.ud_kernels import bierman_update_into, thornton_into

    n = len(x0)
    x = x0.astype(dtype).copy()
    U, d = (a.astype(dtype) for a in ud_factor(P0))
    Uq, dq = (a.astype(dtype) for a in ud_factor(Q))
    F, H, R_diag = F.astype(dtype), H.astype(dtype), R_diag.astype(dtype)
    f, b, xt = np.zeros(n, dtype), np.zeros(n, dtype), np.zeros(n, dtype)
    W, dw = np.zeros((n, 2 * n), dtype), np.zeros(2 * n, dtype)
    xs, Ps = [], []
    for z in zs.astype(dtype):
        thornton_into(x, U, d, F, Uq, dq, W, dw, xt)
        bierman_update_into(x, U, d, z, H, R_diag, f, b)
        xs.append(x.copy())
        Ps.append(ud_to_cov(U, d))
    return np.array(xs), np.array(Ps), U, d


def test_compiled_ud_kernels_equal_the_joseph_kf_in_float64():
    R = np.diag(np.diag(SYS.R))
    xs, Ps, _, _ = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, R)
    kx, kP, _, _ = run_ud_kernels(np.diag(R), np.float64)
    assert rel_err(kx, xs) < 1e-9 and rel_err(kP, Ps) < 1e-9


@pytest.mark.parametrize("r", [5e-8, 1e-6])
def test_compiled_ud_kernels_in_float32_keep_p_positive_definite_and_right(r):
    F, H, Q, R, zs = _stress(r)
    _, _, U, d = run_ud_kernels(np.diag(R), np.float32, zs, F, H, Q, np.zeros(2), np.eye(2))
    assert U.dtype == np.float32 and d.dtype == np.float32 and np.all(d > 0.0)
    lam = np.linalg.eigvalsh(ud_to_cov(U.astype(np.float64), d.astype(np.float64)))
    assert np.all(np.abs(lam / _float64_truth(r) - 1.0) < 1e-3), (lam, _float64_truth(r))


def test_hinf_equals_its_information_form_riccati():
    """Independent of FilterPy: P L = (P⁻¹ − θ S̄ + Hᵀ R⁻¹ H)⁻¹, so K = (·)⁻¹ Hᵀ R⁻¹ and
    Pₖ₊₁ = F (·)⁻¹ Fᵀ + Q. (The chapter's gain, P Hᵀ (H P Hᵀ + R − γ⁻² Lᵀ L P)⁻¹, adds an n × n term
    to an m × m one: it is not defined unless m = n.)"""
    S_bar, theta = np.diag([1.0, 1.0, 0.2, 0.2]), 0.08
    x, P = SYS.x0, SYS.P0
    Ri = np.linalg.inv(SYS.R)
    for z in SYS.zs:
        x_next, P_next, K = hinf_step(x, P, z, SYS.F, SYS.H, SYS.Q, SYS.R, S_bar, theta)
        M = np.linalg.inv(np.linalg.inv(P) - theta * S_bar + SYS.H.T @ Ri @ SYS.H)
        assert rel_err(K, M @ SYS.H.T @ Ri) < 1e-9
        assert rel_err(P_next, SYS.F @ M @ SYS.F.T + SYS.Q) < 1e-9
        x, P = x_next, P_next
