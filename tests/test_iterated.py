"""Iterated update (estimator/eskf/gauss_newton.py): its fixed point is the single-step MAP.

The MAP is computed independently with scipy.optimize.least_squares on the stacked whitened
residual [P^-½ (x ⊟ x̄); R^-½ (z − h(x))]; rotations on the scipy side use
scipy.spatial.transform.Rotation (which stores [x, y, z, w]).
"""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from estimator.eskf.gauss_newton import IT_ARMIJO, IT_CONVERGED, IT_GN, IT_LM
from tests.iterated_models import map_update

TIGHT = dict(xtol=1e-15, ftol=1e-15, gtol=1e-15)


def scipy_map(residual, x0):
    return least_squares(residual, x0, **TIGHT).x


def atan_map(xbar, P, z, R):
    return scipy_map(lambda x: [(x[0] - xbar) / np.sqrt(P), (z - np.arctan(x[0])) / np.sqrt(R)], [xbar])[0]


# ---------------------------------------------------------------- h(x) = atan(x), prior at 5
ATAN_CASES = [(1.0, 0.01, 0.0), (4.0, 0.01, 0.5), (100.0, 1e-4, 0.0), (1.0, 0.1, 1.0)]


@pytest.mark.parametrize("P,R,z", ATAN_CASES)
@pytest.mark.parametrize("mode", [IT_GN, IT_LM, IT_ARMIJO])
def test_atan_fixed_point_is_the_map(P, R, z, mode):
    ref = atan_map(5.0, P, z, R)
    x, Pp, code, info, _ = map_update("atan", [5.0], P, z, R, mode=mode, max_iter=60, tol=1e-12)
    assert code == IT_CONVERGED, info
    assert x[0] == pytest.approx(ref, abs=1e-8)
    # posterior covariance = inverse Gauss-Newton Hessian at the fixed point
    h = 1.0 / (1.0 + x[0] ** 2)
    assert Pp[0, 0] == pytest.approx(1.0 / (1.0 / P + h * h / R), rel=1e-9)


def test_atan_plain_ekf_is_far_from_the_map():
    """One iteration (the EKF, linearised at the flat prior slope) overshoots; iterating reaches the MAP."""
    ref = atan_map(5.0, 1.0, 0.0, 0.01)
    x1, *_ = map_update("atan", [5.0], 1.0, 0.0, 0.01, max_iter=1)
    x4, _, _, info, _ = map_update("atan", [5.0], 1.0, 0.0, 0.01, max_iter=4)
    assert abs(x1[0] - ref) > 0.3            # EKF: 0.40 vs MAP 0.050
    assert abs(x4[0] - ref) < abs(x1[0] - ref)


@pytest.mark.parametrize("P,R,z", ATAN_CASES[1:])
def test_dropping_the_prior_shift_leaves_the_map(P, R, z):
    ref = atan_map(5.0, P, z, R)
    x, *_ = map_update("atan", [5.0], P, z, R, mode=IT_ARMIJO, max_iter=60, tol=1e-12)
    xb, *_ = map_update("atan", [5.0], P, z, R, mode=IT_ARMIJO, max_iter=60, tol=1e-12, shift=False)
    assert x[0] == pytest.approx(ref, abs=1e-8)
    assert abs(xb[0] - ref) > 1e-6          # 100× the MAP tolerance: re-centring the prior fits z alone
    assert abs(np.arctan(xb[0]) - z) < abs(np.arctan(ref) - z)


# an oscillating case: loose prior, tight measurement, Gauss-Newton overshoots like Newton on atan
OSC_P, OSC_R, OSC_Z = 1e3, 1e-4, 0.3


def test_armijo_never_accepts_a_cost_increase():
    rng = np.random.default_rng(7)
    cases = [(OSC_P, OSC_R, OSC_Z)]
    cases += [(10 ** rng.uniform(-1, 4), 10 ** rng.uniform(-5, -1), rng.uniform(-1, 1.4)) for _ in range(20)]
    for P, R, z in cases:
        _, _, code, info, cost = map_update("atan", [5.0], P, z, R, mode=IT_ARMIJO, max_iter=60, tol=1e-12)
        assert code == IT_CONVERGED, (P, R, z, info)
        assert np.all(np.diff(cost) <= 0.0), (P, R, z, cost)
    # the undamped iteration does accept increases here, so the check above can fail
    _, _, _, _, cost_gn = map_update("atan", [5.0], OSC_P, OSC_Z, OSC_R, mode=IT_GN, max_iter=60, tol=1e-12)
    assert np.any(np.diff(cost_gn) > 0.0)


def test_lm_converges_where_gauss_newton_oscillates():
    ref = atan_map(5.0, OSC_P, OSC_Z, OSC_R)
    xg, _, code_g, info_g, cost_g = map_update("atan", [5.0], OSC_P, OSC_Z, OSC_R, mode=IT_GN, max_iter=50, tol=1e-12)
    xl, _, code_l, info_l, cost_l = map_update("atan", [5.0], OSC_P, OSC_Z, OSC_R, mode=IT_LM, max_iter=50, tol=1e-12)
    assert code_g != IT_CONVERGED and abs(xg[0] - ref) > 1.0
    assert code_l == IT_CONVERGED and xl[0] == pytest.approx(ref, abs=1e-8)
    assert info_l["iterations"] <= 20
    assert np.all(np.diff(cost_l) <= 0.0)   # LM accepts only steps with gain ratio ρ > 0


# ---------------------------------------------------------------- range-bearing
def range_bearing_case():
    p_true = 5.0 * np.array([np.cos(1.2), np.sin(1.2)])
    z = np.array([np.hypot(*p_true) + 0.02, np.arctan2(p_true[1], p_true[0]) - 0.01])
    return np.array([10.0, 0.0]), np.diag([25.0, 16.0]), z, np.diag([0.01, 1e-4])


def rb_residual(p, pbar, P, z, R):
    Li = np.linalg.cholesky(np.linalg.inv(P)).T      # scipy side only: whitening of the prior
    e = z[1] - np.arctan2(p[1], p[0])
    e = (e + np.pi) % (2 * np.pi) - np.pi
    return np.concatenate([Li @ (p - pbar), [(z[0] - np.hypot(*p)) / np.sqrt(R[0, 0]), e / np.sqrt(R[1, 1])]])


@pytest.mark.parametrize("mode", [IT_GN, IT_LM, IT_ARMIJO])
def test_range_bearing_fixed_point_is_the_map(mode):
    pbar, P, z, R = range_bearing_case()
    ref = scipy_map(lambda p: rb_residual(p, pbar, P, z, R), pbar)
    x, Pp, code, info, _ = map_update("range_bearing", pbar, P, z, R, mode=mode, max_iter=60, tol=1e-12)
    assert code == IT_CONVERGED, info
    assert np.allclose(x, ref, atol=1e-8, rtol=0)
    assert np.all(np.linalg.eigvalsh(Pp) > 0)
    xb, *_ = map_update("range_bearing", pbar, P, z, R, mode=mode, max_iter=60, tol=1e-12, shift=False)
    assert np.max(np.abs(xb - ref)) > 1e-4


# ---------------------------------------------------------------- SO(3): the IKFoM correction Jacobian
def quat_wxyz(rot):
    q = rot.as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


def vectors_case():
    qbar = Rotation.from_rotvec([0.3, -0.2, 0.5])
    phi_true = np.array([0.5, -0.35, 0.6])                 # 0.86 rad from the prior: J_r⁻¹ ≠ I
    q_true = qbar * Rotation.from_rotvec(phi_true)         # right perturbation q = q̄ ⊗ Exp(φ)
    v = np.array([[0.0, 0.0, 1.0], [0.5, 0.1, 0.8]])
    z = np.concatenate([q_true.inv().apply(vk) for vk in v]) + 0.01 * np.array([1, -2, 1, 0, 2, -1])
    P = np.diag([0.6, 0.5, 0.7]) ** 2
    R = np.eye(6) * 1e-4
    return qbar, P, z, R, v


def vectors_map(qbar, P, z, R, v):
    Li = np.linalg.cholesky(np.linalg.inv(P)).T

    def res(phi):
        q = qbar * Rotation.from_rotvec(phi)
        h = np.concatenate([q.inv().apply(vk) for vk in v])
        return np.concatenate([Li @ phi, (z - h) / np.sqrt(np.diag(R))])
    return scipy_map(res, np.zeros(3))


@pytest.mark.parametrize("mode", [IT_GN, IT_LM, IT_ARMIJO])
def test_so3_fixed_point_is_the_map_and_needs_the_correction_jacobian(mode):
    qbar, P, z, R, v = vectors_case()
    phi_ref = vectors_map(qbar, P, z, R, v)
    xbar = quat_wxyz(qbar)
    x, _, code, info, _ = map_update("vectors", xbar, P, z, R, prm=v.ravel(), mode=mode, max_iter=60, tol=1e-12)
    assert code == IT_CONVERGED, info
    phi = (qbar.inv() * Rotation.from_quat([x[1], x[2], x[3], x[0]])).as_rotvec()
    assert np.allclose(phi, phi_ref, atol=1e-8, rtol=0)
    xj, *_ = map_update("vectors", xbar, P, z, R, prm=v.ravel(), mode=mode, max_iter=60, tol=1e-12, use_jac=False)
    phij = (qbar.inv() * Rotation.from_quat([xj[1], xj[2], xj[3], xj[0]])).as_rotvec()
    assert np.max(np.abs(phij - phi_ref)) > 1e-6          # A = I instead of J_r⁻¹: 100× off the tolerance


def test_linear_model_is_one_kalman_update():
    """With h linear the iteration stops after one step, equal to FilterPy's Joseph update."""
    rng = np.random.default_rng(3)
    n, m = 5, 3
    A = rng.normal(size=(n, n))
    P = A @ A.T + n * np.eye(n)
    H = rng.normal(size=(m, n))
    R = np.diag(rng.uniform(0.5, 2.0, m))
    xbar, z = rng.normal(size=n), rng.normal(size=m)
    x, Pp, code, info, _ = map_update("linear", xbar, P, z, R, prm=H.ravel(), max_iter=4, tol=1e-9)
    kf = KalmanFilter(dim_x=n, dim_z=m)
    kf.x, kf.P, kf.H, kf.R = xbar.copy(), P.copy(), H, R
    kf.update(z)
    assert code == IT_CONVERGED and info["accepted"] == 1
    assert np.allclose(x, kf.x, atol=1e-10, rtol=0)
    assert np.allclose(Pp, kf.P, atol=1e-10, rtol=0)


def test_default_four_iterations_close_most_of_the_gap():
    """With the default budget (4) Gauss-Newton is within 1e-4 of the MAP where the EKF step is 0.16…7 off.

    Iterations to converge to 1e-10 are printed for the closing note (range-bearing 6, vectors 9).
    """
    qbar, P, z, R, v = vectors_case()
    phi_ref = vectors_map(qbar, P, z, R, v)
    pbar, Pr, zr, Rr = range_bearing_case()
    p_ref = scipy_map(lambda p: rb_residual(p, pbar, Pr, zr, Rr), pbar)

    def err_vec(k):
        x, _, _, info, _ = map_update("vectors", quat_wxyz(qbar), P, z, R, prm=v.ravel(), max_iter=k, tol=1e-10)
        phi = (qbar.inv() * Rotation.from_quat([x[1], x[2], x[3], x[0]])).as_rotvec()
        return np.max(np.abs(phi - phi_ref)), info["iterations"]

    def err_rb(k):
        x, _, _, info, _ = map_update("range_bearing", pbar, Pr, zr, Rr, max_iter=k, tol=1e-10)
        return np.max(np.abs(x - p_ref)), info["iterations"]
    for err in (err_vec, err_rb):
        e1, _ = err(1)
        e4, _ = err(4)
        _, n_conv = err(60)
        print(f"\n{err.__name__}: EKF {e1:.3g}, 4 iterations {e4:.3g}, converged after {n_conv}")
        assert e1 > 0.1 and e4 < 1e-4 and n_conv <= 12


# ---------------------------------------------------------------- the ESKF's own state and models
def eskf_pair(seed, yaw_err=0.0):
    from estimator.eskf.filter import Eskf
    rng = np.random.default_rng(seed)
    f = Eskf(layout="eskf")
    L = f.layout
    x = np.zeros(L.nx)
    x[L.x["att"]] = quat_wxyz(Rotation.from_euler("ZYX", [0.7, 0.05, -0.03]))
    x[L.x["vel"]] = [12.0, 1.0, -0.5]
    x[L.x["pos"]] = [100.0, -40.0, -20.0]
    x[L.x["mag_bias"]] = [0.01, -0.005, 0.002]
    A = rng.normal(size=(L.ndx, L.ndx))
    C = A @ A.T / L.ndx + np.eye(L.ndx)
    s = np.ones(L.ndx)
    s[L.dx["att"]] = [0.02, 0.02, 0.5 if yaw_err else 0.02]
    s[L.dx["vel"]], s[L.dx["pos"]] = 0.3, 1.5
    s[L.dx["gyro_bias"]], s[L.dx["accel_bias"]] = 1e-3, 0.05
    s[L.dx["mag_bias"]], s[L.dx["baro_bias"]], s[L.dx["gnss_bias"]] = 0.02, 0.5, 0.8
    P = C * np.outer(s, s) / np.sqrt(np.outer(np.diag(C), np.diag(C)))
    f.x[:] = x
    f.P[:] = P
    return f, rng


def test_iterated_eskf_gnss_pos_is_the_eskf_update():
    """Linear in the error state: one Gauss-Newton step is the ESKF's fusion (reset included to first order)."""
    from estimator.eskf.filter import Eskf, fuse_direct
    from estimator.smoothing.rts import eskf_minus
    from tests.iterated_eskf import EskfIterated
    f, rng = eskf_pair(0)
    g = Eskf(layout="eskf")
    g.x[:], g.P[:] = f.x, f.P
    L = f.layout
    z = np.array(f.x[L.x["pos"]]) + np.array([0.8, -0.5, 1.1])
    var = np.array([1.0, 1.0, 2.0])
    fuse_direct(g, "gnss_pos", 0, z, var)
    code, iters = EskfIterated(f, tol=1e-12, max_iter=10).fuse("gnss_pos", z, var)
    assert code == IT_CONVERGED and iters <= 3
    d = eskf_minus(L, np.array(f.x), np.array(g.x))
    assert np.max(np.abs(d)) < 1e-6                         # second-order manifold terms only
    assert np.allclose(f.P, g.P, rtol=1e-3, atol=1e-9)


def test_iterated_eskf_mag_with_a_large_heading_error_reaches_the_map():
    from estimator.smoothing.rts import eskf_minus, eskf_plus
    from tests.iterated_eskf import EskfIterated
    f, rng = eskf_pair(1, yaw_err=0.4)
    L = f.layout
    xbar, P = np.array(f.x), np.array(f.P)
    m_ned = np.array(f.cfg.mag_ned_gauss)
    q_true = Rotation.from_quat(np.roll(xbar[L.x["att"]], -1)) * Rotation.from_euler("z", 0.4)
    z = q_true.inv().apply(m_ned) + xbar[L.x["mag_bias"]]
    var = np.full(3, 0.005 ** 2)
    Li = np.linalg.cholesky(np.linalg.inv(P)).T

    def res(xi):
        xx = eskf_plus(L, xbar, xi)
        h = Rotation.from_quat(np.roll(xx[L.x["att"]], -1)).inv().apply(m_ned) + xx[L.x["mag_bias"]]
        return np.concatenate([Li @ xi, (z - h) / np.sqrt(var)])
    xi_ref = scipy_map(res, np.zeros(L.ndx))
    it = EskfIterated(f, mode=IT_ARMIJO, tol=1e-12, max_iter=40)
    code, iters = it.fuse("mag", z, var)
    assert code == IT_CONVERGED
    xi = eskf_minus(L, np.array(f.x), xbar)
    assert np.allclose(xi, xi_ref, atol=1e-8, rtol=0), np.max(np.abs(xi - xi_ref))
    # the one-step EKF stops well short of it
    f1, _ = eskf_pair(1, yaw_err=0.4)
    EskfIterated(f1, max_iter=1).fuse("mag", z, var)
    assert np.max(np.abs(eskf_minus(L, np.array(f1.x), xbar) - xi_ref)) > 1e-3
    print(f"\nESKF mag, 0.4 rad heading error: Armijo-IEKF converged in {iters} iterations")
