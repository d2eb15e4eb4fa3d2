"""RTS, URTSS and the fixed-lag smoother against FilterPy (issue 21)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import FixedLagSmoother, MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman import rts_smoother as fp_rts
from reference_systems import constant_velocity_2d, rel_err

from estimator.reference.fixed_lag import fixed_lag_smooth
from estimator.reference.kf import kf_filter
from estimator.reference.rts import rts_smooth, urts_smooth
from estimator.reference.sigma_points import merwe_points
from estimator.reference.ukf import ukf_predict, ukf_update

TOL = 1e-10
SYS = constant_velocity_2d()
XS, PS, _, _ = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R)


def test_rts_matches_filterpy_rts_smoother():
    T = len(XS)
    xs, Ps, _ = rts_smooth(XS, PS, SYS.F, SYS.Q)
    fx, fP, _, _ = fp_rts(XS, PS, [SYS.F] * T, [SYS.Q] * T)
    assert rel_err(xs, fx) < TOL and rel_err(Ps, fP) < TOL
    assert np.all(np.trace(Ps, axis1=1, axis2=2) <= np.trace(PS, axis1=1, axis2=2) + 1e-12)


def test_rts_with_time_varying_f_matches_filterpy_and_a_shifted_f_does_not():
    T = len(XS)
    rng = np.random.default_rng(5)
    Fs = np.array([SYS.F + 0.01 * rng.normal(size=(4, 4)) for _ in range(T)])
    Qs = np.array([SYS.Q * (1 + 0.5 * np.sin(k)) for k in range(T)])
    xs, Ps, _ = rts_smooth(XS, PS, Fs, Qs)
    fx, fP, _, _ = fp_rts(XS, PS, Fs, Qs)
    assert rel_err(xs, fx) < TOL and rel_err(Ps, fP) < TOL
    xb, _, _ = rts_smooth(XS, PS, np.roll(Fs, 1, axis=0), Qs)     # off-by-one in the indexing
    assert rel_err(xb, fx) > 1e-6


DT = 0.05


def _pendulum(x):
    return np.array([x[0] + DT * x[1], x[1] - DT * 9.81 * np.sin(x[0])])


def _angle(x):
    return np.array([x[0]])


def test_urtss_matches_filterpy_ukf_rts_smoother_on_a_nonlinear_pendulum():
    rng = np.random.default_rng(8)
    x, zs = np.array([0.8, 0.0]), []
    for _ in range(80):
        x = _pendulum(x) + rng.normal(0, [1e-3, 1e-2])
        zs.append(_angle(x) + rng.normal(0, 0.05, 1))
    zs = np.array(zs)
    Q, R = np.diag([1e-6, 1e-4]), np.array([[0.05 ** 2]])
    alpha, beta, kappa = 0.5, 2.0, 1.0
    u = UnscentedKalmanFilter(2, 1, DT, _angle, lambda x, dt: _pendulum(x),
                              MerweScaledSigmaPoints(2, alpha, beta, kappa))
    u.x, u.P, u.Q, u.R = np.array([0.7, 0.1]), np.diag([0.1, 0.1]), Q, R
    mu, cov = u.batch_filter(zs)
    fx, fP, _ = u.rts_smoother(mu, cov)
    ps = merwe_points(2, alpha, beta, kappa)
    # our UKF gives the same forward pass, and our URTSS the same backward pass
    x, P, ours_mu = np.array([0.7, 0.1]), np.diag([0.1, 0.1]), []
    for z in zs:
        x, P, _ = ukf_predict(x, P, _pendulum, Q, ps)
        x, P, _ = ukf_update(x, P, z, _angle, R, ps)
        ours_mu.append(x)
    assert rel_err(ours_mu, mu) < TOL
    xs, Ps, _ = urts_smooth(mu, cov, _pendulum, Q, ps)
    assert rel_err(xs, fx) < TOL and rel_err(Ps, fP) < TOL
    xb, _, _ = urts_smooth(mu, cov, _pendulum, 1.01 * Q, ps)
    assert rel_err(xb, fx) > 1e-8


def test_urtss_equals_the_linear_rts_on_a_linear_system():
    xs, Ps, _ = rts_smooth(XS, PS, SYS.F, SYS.Q)
    ux, uP, _ = urts_smooth(XS, PS, lambda x: SYS.F @ x, SYS.Q, merwe_points(4))
    assert rel_err(ux, xs) < TOL and rel_err(uP, Ps) < TOL


@pytest.mark.parametrize("lag", [0, 1, 5, 12])
def test_fixed_lag_is_the_rts_of_each_window(lag):
    """x̂ₖ|ₖ₊L must equal the RTS over z₀..zₖ₊L at step k: the definition of the fixed-lag estimate."""
    xl, Pl = fixed_lag_smooth(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R, lag)
    T = len(SYS.zs)
    for k in range(0, T, 7):
        end = min(k + lag, T - 1) + 1
        xw, Pw, _ = rts_smooth(XS[:end], PS[:end], SYS.F, SYS.Q)
        assert rel_err(xl[k], xw[k]) < TOL and rel_err(Pl[k], Pw[k]) < TOL, k
    if lag == 0:
        assert rel_err(xl, XS) < TOL


def test_fixed_lag_with_the_whole_flight_equals_the_rts():
    T = len(SYS.zs)
    xl, Pl = fixed_lag_smooth(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R, T - 1)
    xs, Ps, _ = rts_smooth(XS, PS, SYS.F, SYS.Q)
    assert rel_err(xl, xs) < TOL and rel_err(Pl, Ps) < TOL
    xs5, _ = fixed_lag_smooth(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R, 5)
    assert rel_err(xs5, xs) > 1e-6                  # a short lag is not the RTS


def test_filterpy_fixed_lag_smoother_is_not_the_fixed_lag_estimate():
    """FilterPy 2.0's FixedLagSmoother filters as our KF does, but its lagged estimates differ from
    x̂ₖ|ₖ₊L (the window RTS, which ours matches to 1e-10) by far more than rounding (0.12 of the
    state's scale on this run). Recorded so that a FilterPy fix shows up here."""
    lag = 5
    fl = FixedLagSmoother(4, 2, lag)
    fl.F, fl.H, fl.Q, fl.R = SYS.F, SYS.H, SYS.Q, SYS.R
    fl.x, fl.P = SYS.x0.reshape(4, 1).copy(), SYS.P0.copy()
    fp_s, fp_f = fl.smooth_batch([z.reshape(2, 1) for z in SYS.zs], lag)
    assert rel_err(fp_f[:, :, 0], XS) < TOL
    ours, _ = fixed_lag_smooth(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R, lag)
    T = len(SYS.zs)
    body = slice(lag, T - lag)                       # FilterPy's first and last L are filter output
    assert rel_err(fp_s[body, :, 0], ours[body]) > 1e-3
    # nor is it our lag − 1 (FilterPy's N counts the step's own measurement)
    ours_m1, _ = fixed_lag_smooth(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R, lag - 1)
    assert rel_err(fp_s[body, :, 0], ours_m1[body]) > 1e-3
