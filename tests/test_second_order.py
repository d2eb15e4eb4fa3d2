"""The second-order mean correction against Monte Carlo over the true (nonlinear) dynamics.

The rotations use scipy's ``Rotation`` (an independent reference for Exp/Log); the errors are
drawn from the covariance the correction reads, in the ESKF's right, body-frame convention.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.core.layout import eskf_layout
from estimator.eskf.second_order import second_order_means

N_MC = 400_000


def _setup(seed):
    rng = np.random.default_rng(seed)
    L = eskf_layout("eskf")
    x = np.zeros(L.nx)
    q = Rotation.random(random_state=rng).as_quat()          # [x, y, z, w]
    x[L.x["att"]] = [q[3], q[0], q[1], q[2]]
    # joint Gaussian of δθ (σ 0.05 rad), δb_g (0.01 rad/s), δb_a (0.3 m/s²), strongly correlated
    sig = np.r_[[0.05] * 3, [0.01] * 3, [0.3] * 3]
    C = np.corrcoef(rng.standard_normal((9, 40)))            # a random, well-conditioned correlation
    S = C * np.outer(sig, sig)
    P = np.eye(L.ndx) * 1e-6
    idx = np.r_[np.arange(L.ndx)[L.dx["att"]], np.arange(L.ndx)[L.dx["gyro_bias"]],
                np.arange(L.ndx)[L.dx["accel_bias"]]]
    P[np.ix_(idx, idx)] = S
    draws = rng.multivariate_normal(np.zeros(9), S, size=N_MC)
    return L, x, P, draws, Rotation.from_quat(q), rng


@pytest.mark.parametrize("seed", [1, 2])
def test_velocity_mean_matches_monte_carlo(seed):
    L, x, P, d, R_hat, rng = _setup(seed)
    f_hat = np.array([1.5, -2.0, -9.0])
    dt = 1.0
    dv0, dv1, dv2, _, _, _ = second_order_means(x, P, L.lay, *f_hat, dt)
    formula = np.array([dv0, dv1, dv2])
    dth, dba = d[:, 0:3], d[:, 6:9]
    # E[R̂ Exp(δθ)(f̂ − δb_a)] − R̂ f̂ over the true rotation
    R_true = R_hat * Rotation.from_rotvec(dth)
    # take out the first-order (zero-mean) part per sample, R̂([δθ]× f̂ − δb_a): what stays is the
    # second-order part whose mean the formula claims, with far less Monte Carlo noise
    resid = R_true.apply(f_hat - dba) - R_hat.apply(f_hat + np.cross(dth, f_hat) - dba)
    mc, se = resid.mean(axis=0), resid.std(axis=0) / np.sqrt(N_MC)
    assert np.all(np.abs(formula - mc) < 6 * se + 1e-3 * np.abs(formula).max()), (formula, mc, se)
    # both terms matter: dropping the cross-covariance term is caught
    it, ia = L.dx["att"].start, L.dx["accel_bias"].start
    c_a = np.array([P[it + 1, ia + 2] - P[it + 2, ia + 1], P[it + 2, ia] - P[it, ia + 2],
                    P[it, ia + 1] - P[it + 1, ia]])
    without_cross = formula + R_hat.apply(c_a)
    assert np.max(np.abs(without_cross - mc) / se) > 10


@pytest.mark.parametrize("seed", [3, 4])
def test_attitude_mean_drift_matches_monte_carlo(seed):
    L, x, P, d, R_hat, rng = _setup(seed)
    w_hat = np.array([0.3, -0.2, 0.5])
    dt = 0.01
    _, _, _, p0, p1, p2 = second_order_means(x, P, L.lay, 0.0, 0.0, -9.8, dt)
    formula = np.array([p0, p1, p2])
    dth, dbg = d[:, 0:3], d[:, 3:6]
    R_true = R_hat * Rotation.from_rotvec(dth)
    Rn = R_hat * Rotation.from_rotvec(w_hat * dt)
    Rt = R_true * Rotation.from_rotvec((w_hat - dbg) * dt)
    dth1 = (Rn.inv() * Rt).as_rotvec()
    # take out the first-order (linear, zero-mean) part per sample; what stays is second order
    lin = Rotation.from_rotvec(w_hat * dt).inv().apply(dth) - dbg * dt
    resid = dth1 - lin
    mc, se = resid.mean(axis=0), resid.std(axis=0) / np.sqrt(N_MC)
    assert np.all(np.abs(formula - mc) < 6 * se + 2e-3 * np.abs(formula).max()), (formula, mc, se)
    assert np.abs(formula).max() > 30 * se.max()            # the effect is resolved, not noise


def test_no_bias_blocks_no_cross_terms():
    L = eskf_layout("eskf15")
    x = np.zeros(L.nx)
    x[0] = 1.0
    P = np.eye(L.ndx) * 1e-4
    dv0, dv1, dv2, p0, p1, p2 = second_order_means(x, P, L.lay, 0.0, 0.0, -9.8, 0.01)
    # uncorrelated errors: only the 1 − cos term, ½(P_θθ − tr P_θθ I) f̂ = −1e-4 f̂ along f̂
    assert (p0, p1, p2) == (0.0, 0.0, 0.0)
    assert np.allclose([dv0, dv1, dv2], [0.0, 0.0, 1e-4 * 9.8 * 0.01], rtol=1e-12, atol=0)


def _eskf_with_cross_cov(second_order: bool):
    from estimator.eskf.filter import Eskf, EskfConfig

    f = Eskf(EskfConfig(second_order=second_order), layout="eskf")
    L = f.layout
    f.x[L.x["att"].start] = 1.0
    f.x[L.x["gnss_bias"]] = [1.0, -2.0, 0.5]
    P = np.eye(L.ndx) * 1e-4
    it, ia, ig = L.dx["att"].start, L.dx["accel_bias"].start, L.dx["gyro_bias"].start
    P[it, ia + 1] = P[ia + 1, it] = 5e-5            # δθ_x correlated with δb_a,y
    P[it + 1, ig + 2] = P[ig + 2, it + 1] = 2e-6     # δθ_y correlated with δb_g,z
    f.P[:] = P
    return f, P


def test_kernel_applies_the_terms_only_when_enabled_and_always_decays_the_gnss_bias():
    from estimator.eskf.filter import predict_direct
    from estimator.eskf.kernels import nominal_step

    dt = 0.01
    f_meas = np.array([0.0, 0.0, -9.80665])
    out = {}
    for on in (False, True):
        f, P = _eskf_with_cross_cov(on)
        L = f.layout
        x_nom = f.x.copy()
        nominal_step(x_nom, L.lay, f.prm, 0.0, 0.0, 0.0, *f_meas, dt)     # the first-order part alone
        predict_direct(f, np.zeros(3), f_meas, dt)
        out[on] = (f.x.copy(), x_nom, L, P)
    x_off, nom_off, L, P = out[False]
    x_on, nom_on, _, _ = out[True]
    tau = 60.0
    assert np.allclose(x_off[L.x["gnss_bias"]], np.array([1.0, -2.0, 0.5]) * np.exp(-dt / tau), rtol=1e-14)
    assert np.array_equal(x_off[L.x["vel"]], nom_off[L.x["vel"]])           # off: first order only
    dv0, dv1, dv2, p0, p1, p2 = second_order_means(nom_on, P, L.lay, *f_meas, dt)
    assert np.allclose(x_on[L.x["vel"]] - nom_on[L.x["vel"]], [dv0, dv1, dv2], atol=1e-15)
    assert abs(dv0) + abs(dv1) + abs(dv2) > 1e-7 and abs(p0) + abs(p1) + abs(p2) > 1e-10
    q = x_on[L.x["att"]]
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and not np.array_equal(q, nom_on[L.x["att"]])
