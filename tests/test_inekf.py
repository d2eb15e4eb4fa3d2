"""InEKF (right-invariant on SE₂(3), X = Exp(ξ) X̂): group properties, Jacobians, kernels, closed loop.

Every reference here is independent of the kernels: SE₂(3) as 5×5 matrices with scipy's expm/logm,
quaternions through scipy's Rotation, physical measurement functions written out in NumPy.
Retraction on the manifold (the filter's error definition): X = Exp(ξ) X̂ about the local
origin o, b = b̂ + δb.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
import scipy.linalg as sla
from numba import njit
from scipy.spatial.transform import Rotation

from estimator.core import se23
from estimator.core.layout import HDR_STRIDE, INEKF_PACK
from estimator.core.params import IV, PRM
from estimator.core.status import MEAS
from estimator.eskf.filter import EskfConfig
from estimator.inekf import kernels as K
from estimator.inekf.filter import Inekf, inekf_layout

L = inekf_layout()
N = L.ndx
D = L.dx
G0 = 9.80665
DEG = np.pi / 180


# ------------------------------------------------------------------------------------------
# independent SE₂(3) reference (5×5 matrices)
# ------------------------------------------------------------------------------------------
def skew(a):
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def hat(xi):
    M = np.zeros((5, 5))
    M[:3, :3] = skew(xi[:3])
    M[:3, 3] = xi[3:6]
    M[:3, 4] = xi[6:9]
    return M


def vee(M):
    return np.concatenate([[M[2, 1], M[0, 2], M[1, 0]], M[:3, 3], M[:3, 4]])


def X_of(R, v, p):
    X = np.eye(5)
    X[:3, :3] = R
    X[:3, 3] = v
    X[:3, 4] = p
    return X


def rot_of(q_wxyz):
    return Rotation.from_quat([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]]).as_matrix()


def quat_of(R):
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def random_X(rng):
    return X_of(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * 20, rng.normal(size=3) * 50)


def imu_field(X, w, a, gz):
    """The 5×5 tangent f(X) = [[R[ω]×, R a + g, v]] of the IMU dynamics (NumPy reference)."""
    F = np.zeros((5, 5))
    R, v = X[:3, :3], X[:3, 3]
    F[:3, :3] = R @ skew(w)
    F[:3, 3] = R @ a + np.array([0.0, 0.0, gz])
    F[:3, 4] = v
    return F


def random_state(rng, pitch=None):
    """Nominal x (storage), local origin o near p̂, random biases."""
    x = np.zeros(L.nx)
    r = Rotation.from_euler("ZYX", [rng.uniform(-3, 3), pitch if pitch is not None else rng.uniform(-1.4, 1.4),
                                    rng.uniform(-3, 3)])
    x[L.x["att"]] = quat_of(r.as_matrix())
    x[L.x["vel"]] = rng.normal(size=3) * 20
    x[L.x["pos"]] = rng.normal(size=3) * 300
    x[L.x["gyro_bias"]] = rng.normal(size=3) * 0.01
    x[L.x["accel_bias"]] = rng.normal(size=3) * 0.2
    x[L.x["mag_bias"]] = rng.normal(size=3) * 0.02
    x[L.x["baro_bias"]] = rng.normal(size=1) * 2
    x[L.x["gnss_bias"]] = rng.normal(size=3)
    org = x[L.x["pos"]] + rng.normal(size=3) * 3
    return x, org


def retract(x, org, dx):
    """x ⊞ dx with the filter's error: X = Exp(ξ) X̂ about o (scipy expm), biases additive."""
    Xh = X_of(rot_of(x[L.x["att"]]), x[L.x["vel"]], x[L.x["pos"]] - org)
    X = sla.expm(hat(dx[:9])) @ Xh
    out = x.copy()
    out[L.x["att"]] = quat_of(X[:3, :3])
    out[L.x["vel"]] = X[:3, 3]
    out[L.x["pos"]] = X[:3, 4] + org
    for b in L.blocks[3:]:
        out[L.x[b.name]] += dx[D[b.name]]
    return out


def test_layout_blocks_are_the_default_eskf_states():
    assert L.ndx == 22 and [b.name for b in L.blocks][:3] == ["att", "vel", "pos"]
    assert (D["att"], D["vel"], D["pos"]) == (slice(0, 3), slice(3, 6), slice(6, 9))
    for name in ("gyro_bias", "accel_bias", "mag_bias", "baro_bias", "gnss_bias"):
        assert L.has(name)


# ------------------------------------------------------------------------------------------
# SE₂(3) helpers
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scale", [1e-9, 1e-3, 0.09, 0.5, 2.5])
def test_se23_exp_log_adjoint_against_expm(scale):
    rng = np.random.default_rng(int(scale * 1e9) % 1000)
    xi = rng.normal(size=9) * scale
    xi[3:] *= 10
    R, v, p, J, q = np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros((3, 3)), np.zeros(4)
    se23.se23_exp(xi, R, v, p, J, q)
    E = sla.expm(hat(xi))
    assert np.allclose(X_of(R, v, p), E, atol=1e-12, rtol=1e-12)
    xi2 = np.zeros(9)
    se23.se23_log(q, v, p, xi2, J)
    assert np.allclose(xi2, xi, atol=1e-10 * max(1.0, scale))
    # Ad_X: X Exp(ξ) X⁻¹ = Exp(Ad_X ξ)
    X = random_X(rng)
    Ad = np.zeros((9, 9))
    se23.se23_adjoint(X[:3, :3].copy(), X[:3, 3].copy(), X[:3, 4].copy(), Ad)
    assert np.allclose(X @ hat(xi) @ np.linalg.inv(X), hat(Ad @ xi), atol=1e-9)
    # ad_ξ: [ξ₁^, ξ₂^] = (ad_ξ₁ ξ₂)^
    xb = rng.normal(size=9)
    ad = np.zeros((9, 9))
    se23.se23_ad(xi, ad)
    assert np.allclose(hat(xi) @ hat(xb) - hat(xb) @ hat(xi), hat(ad @ xb), atol=1e-12)
    # group product and inverse
    Y = random_X(rng)
    Rm, vm, pm = np.zeros((3, 3)), np.zeros(3), np.zeros(3)
    se23.se23_mul(X[:3, :3].copy(), X[:3, 3].copy(), X[:3, 4].copy(), Y[:3, :3].copy(), Y[:3, 3].copy(),
                  Y[:3, 4].copy(), Rm, vm, pm)
    assert np.allclose(X_of(Rm, vm, pm), X @ Y, atol=1e-10)
    se23.se23_inv(X[:3, :3].copy(), X[:3, 3].copy(), X[:3, 4].copy(), Rm, vm, pm)
    assert np.allclose(X_of(Rm, vm, pm), np.linalg.inv(X), atol=1e-10)


def test_so3_left_jacobian_and_inverse():
    rng = np.random.default_rng(7)
    for scale in (1e-8, 1e-3, 0.08, 0.2, 2.0):
        phi = rng.normal(size=3) * scale
        J, Ji = np.zeros((3, 3)), np.zeros((3, 3))
        se23.so3_left_jacobian(*phi, J)
        se23.so3_left_jacobian_inv(*phi, Ji)
        # J_l = Σ [φ]×^k / (k+1)!  (series to convergence as the reference)
        ref, term = np.zeros((3, 3)), np.eye(3)
        for k in range(30):
            ref += term
            term = term @ skew(phi) / (k + 2)
        assert np.allclose(J, ref, atol=1e-14)
        assert np.allclose(J @ Ji, np.eye(3), atol=1e-13)


# ------------------------------------------------------------------------------------------
# dynamics: group affine, state-free SE₂(3) block, A and G against numeric differences
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_imu_dynamics_are_group_affine(seed):
    """f(X₁X₂) = f(X₁)X₂ + X₁f(X₂) − X₁f(I)X₂ for the bias-free IMU dynamics (kernel vector field)."""
    rng = np.random.default_rng(seed)
    w, a = rng.normal(size=3), rng.normal(size=3) * 5
    gz = G0 * rng.uniform(0.5, 1.5)

    def f(X):
        F = np.zeros((5, 5))
        K.imu_vector_field(X[:3, :3].copy(), X[:3, 3].copy(), X[:3, 4].copy(), *w, *a, gz, F)
        assert np.allclose(F, imu_field(X, w, a, gz), atol=1e-12)
        return F

    X1, X2 = random_X(rng), random_X(rng)
    lhs = f(X1 @ X2)
    rhs = f(X1) @ X2 + X1 @ f(X2) - X1 @ f(np.eye(5)) @ X2
    assert np.allclose(lhs, rhs, atol=1e-9 * np.abs(lhs).max())


def _dense_A_G(x, org, prm):
    A, G = np.zeros((N, N)), np.zeros((N, 6 + N - 9))
    K.error_dynamics(x, L.lay, prm, org, A, G)
    return A, G


def _prm():
    return Inekf().prm.copy()


def _xi_dot(x, org, prm, wm, fm, dxi, noise):
    """d/dt of the error (ξ, δb) for a true state x ⊞ dxi (numeric reference, first order in ξ)."""
    xt = retract(x, org, dxi)
    gz = prm[PRM["gravity"]]

    def X_and_field(xs, ng, na):
        R = rot_of(xs[L.x["att"]])
        X = X_of(R, xs[L.x["vel"]], xs[L.x["pos"]] - org)
        w = wm - xs[L.x["gyro_bias"]] - ng
        a = fm - xs[L.x["accel_bias"]] - na
        return X, imu_field(X, w, a, gz)

    Xh, Fh = X_and_field(x, 0.0, 0.0)
    Xt, Ft = X_and_field(xt, noise[0:3], noise[3:6])
    eta = Xt @ np.linalg.inv(Xh)
    W = Ft @ np.linalg.inv(Xt) - eta @ (Fh @ np.linalg.inv(Xh)) @ np.linalg.inv(eta)
    out = np.zeros(N)
    out[:9] = vee(W)
    # bias states: random walks driven by their white inputs; the GNSS bias is Gauss-Markov
    out[9:] = noise[6:]
    gb = D["gnss_bias"]
    out[gb] += -dxi[gb] / prm[PRM["gnss_bias_tau"]]
    return out


@pytest.mark.parametrize("case", range(6))
def test_error_dynamics_A_and_G_match_numeric(case):
    rng = np.random.default_rng(100 + case)
    x, org = random_state(rng, pitch=np.radians(89.0) if case == 0 else None)
    prm = _prm()
    wm, fm = rng.normal(size=3), rng.normal(size=3) * 5 + np.array([0, 0, -G0])
    A, G = _dense_A_G(x, org, prm)
    eps = 1e-6
    nw = G.shape[1]
    An = np.zeros_like(A)
    for j in range(N):
        d = np.zeros(N)
        d[j] = eps
        zero_w = np.zeros(nw)
        An[:, j] = (_xi_dot(x, org, prm, wm, fm, d, zero_w) - _xi_dot(x, org, prm, wm, fm, -d, zero_w)) / (2 * eps)
    Gn = np.zeros_like(G)
    for j in range(nw):
        e = np.zeros(nw)
        e[j] = eps
        zero_x = np.zeros(N)
        Gn[:, j] = (_xi_dot(x, org, prm, wm, fm, zero_x, e) - _xi_dot(x, org, prm, wm, fm, zero_x, -e)) / (2 * eps)
    assert np.linalg.norm(A - An) / max(np.linalg.norm(An), 1e-9) < 1e-6
    assert np.linalg.norm(G - Gn) / max(np.linalg.norm(Gn), 1e-9) < 1e-6


def test_se23_block_is_state_free_and_bias_columns_are_not():
    rng = np.random.default_rng(3)
    prm = _prm()
    blocks, bias_cols = [], []
    for _ in range(5):
        x, org = random_state(rng)
        A, _ = _dense_A_G(x, org, prm)
        blocks.append(A[:9, :9].copy())
        bias_cols.append(A[:9, 9:15].copy())
    expect = np.zeros((9, 9))
    expect[3:6, 0:3] = skew([0.0, 0.0, prm[PRM["gravity"]]])
    expect[6:9, 3:6] = np.eye(3)
    for blk in blocks:
        assert np.array_equal(blk, expect)            # exactly the same, whatever X̂ is
    for k in range(1, 5):
        assert np.linalg.norm(bias_cols[k] - bias_cols[0]) > 1.0


@pytest.mark.parametrize("case", range(3))
def test_sparse_covariance_step_equals_dense_expm(case):
    """cov_core ≡ M_d · expm(A Δt) P (·)ᵀ + G Q_c Gᵀ Δt (origin move d folded in; bias noise as in the ESKF)."""
    rng = np.random.default_rng(200 + case)
    prm = _prm()
    x, _ = random_state(rng, pitch=np.radians(89.0) if case == 0 else None)
    dt = [0.01, 0.001, 0.05][case]
    pr = rng.normal(size=3) * 0.5          # p̂_mid − o_new
    d = rng.normal(size=3) * 0.5           # o_new − o_old
    o_new = x[L.x["pos"]] - pr
    B = rng.normal(size=(N, N))
    P0 = B @ B.T + np.eye(N)
    P = P0.copy()
    R = rot_of(x[L.x["att"]])
    v = x[L.x["vel"]]
    Tr, C, M = np.zeros((9, N)), np.zeros((3, 3, 3)), np.zeros((3, 3))
    K.cov_core(P, L.lay, prm, R.copy(), *v, *pr, *d, dt, Tr, C, M)
    A_old, _ = _dense_A_G(x, o_new - d, prm)            # bias columns about the old origin
    _, G_new = _dense_A_G(x, o_new, prm)                # noise input about the new origin
    Md = np.eye(N)
    Md[6:9, 0:3] = -skew(d)
    Phi = Md @ sla.expm(A_old * dt)
    qc = np.zeros(G_new.shape[1])
    qc[0:3] = prm[PRM["gyro_noise"]] ** 2
    qc[3:6] = prm[PRM["accel_noise"]] ** 2
    Q = G_new[:, :6] @ np.diag(qc[:6]) @ G_new[:, :6].T * dt
    bias_q = np.zeros(N)
    bias_q[D["gyro_bias"]] = prm[PRM["gyro_bias_rw"]] ** 2 * dt
    bias_q[D["accel_bias"]] = prm[PRM["accel_bias_rw"]] ** 2 * dt
    bias_q[D["mag_bias"]] = prm[PRM["mag_bias_rw"]] ** 2 * dt
    bias_q[D["baro_bias"]] = prm[PRM["baro_bias_rw"]] ** 2 * dt
    one_m = 1 - np.exp(-2 * dt / prm[PRM["gnss_bias_tau"]])
    bias_q[D["gnss_bias"]] = np.array([prm[PRM["gnss_bias_sigma"]]] * 2 + [prm[PRM["gnss_bias_sigma_d"]]]) ** 2 * one_m
    expect = Phi @ P0 @ Phi.T + Q + np.diag(bias_q)
    assert np.allclose(P, P.T, atol=0)
    assert np.abs(P - expect).max() / np.abs(expect).max() < 1e-12


# ------------------------------------------------------------------------------------------
# nominal integration
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt,wscale", [(0.001, 0.5), (0.001, 30.0), (0.05, 10.0)])
def test_nominal_step_is_exact_for_a_held_sample(dt, wscale):
    """R Exp(ωΔt), v + RΓ₁fΔt + gΔt, p + vΔt + RΓ₂fΔt² + ½gΔt², against the expm of the body increment."""
    rng = np.random.default_rng(int(dt * 1e4 + wscale))
    x, _ = random_state(rng)
    prm = _prm()
    wm, fm = rng.normal(size=3) * wscale, rng.normal(size=3) * 10
    xk = x.copy()
    xc = np.zeros(K.N_COMP)
    K.nominal_step(xk, xc, L.lay, prm, *wm, *fm, dt)
    w = wm - x[L.x["gyro_bias"]]
    f = fm - x[L.x["accel_bias"]]
    Xi = np.zeros((5, 5))
    Xi[:3, :3] = skew(w)
    Xi[:3, 3] = f
    Xi[3, 4] = 1.0
    Y = sla.expm(Xi * dt)           # body increment: [[ΔR, Δv, Δp], [0, 1, dt], [0, 0, 1]]
    R = rot_of(x[L.x["att"]])
    g = np.array([0.0, 0.0, prm[PRM["gravity"]]])
    v, p = x[L.x["vel"]], x[L.x["pos"]]
    assert np.allclose(rot_of(xk[L.x["att"]]), R @ Y[:3, :3], atol=1e-13)
    assert np.allclose(xk[L.x["vel"]] + xc[0:3] * 0, v + R @ Y[:3, 3] + g * dt, atol=1e-11)
    assert np.allclose(xk[L.x["pos"]], p + v * dt + R @ Y[:3, 4] + 0.5 * g * dt * dt, atol=1e-10)


# ------------------------------------------------------------------------------------------
# measurement models: Jacobians, on the manifold
# ------------------------------------------------------------------------------------------
def h_true(kind, x, prm):
    R = rot_of(x[L.x["att"]])
    lever = prm[PRM["lever_x"]:PRM["lever_x"] + 3]
    if kind == "gnss_pos":
        return x[L.x["pos"]] + R @ lever + x[L.x["gnss_bias"]]
    if kind == "gnss_vel":
        w = prm[PRM["gyro_meas_x"]:PRM["gyro_meas_x"] + 3] - x[L.x["gyro_bias"]]
        return x[L.x["vel"]] + R @ np.cross(w, lever)
    if kind == "baro":
        return np.array([-x[L.x["pos"]][2] + x[L.x["baro_bias"]][0]])
    if kind.startswith("mag"):
        return R.T @ prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] + x[L.x["mag_bias"]]
    raise KeyError(kind)


MODELS = {"gnss_pos": K.gnss_pos_model, "gnss_vel": K.gnss_vel_model, "baro": K.baro_model,
          "mag": K.mag_model, "mag_aniso": K.mag_model}


def innovation_and_H(kind, x, org, prm, z, r):
    y, Hc, hcols, R = np.zeros(6), np.zeros((6, 12)), np.zeros(12, np.int64), np.zeros((3, 3))
    zz = np.zeros(6)
    zz[:len(z)] = z
    rr = np.ones(6)
    rr[:len(r)] = r
    m, nh = MODELS[kind](x, L.lay, prm, org, zz, rr, y, Hc, hcols, R)
    H = np.zeros((m, N))
    for c in range(nh):
        H[:, hcols[c]] += Hc[:m, c]
    return y[:m].copy(), H


@pytest.mark.parametrize("kind", list(MODELS))
@pytest.mark.parametrize("case", range(6))
def test_measurement_jacobian_matches_numeric(kind, case):
    """y(x̂, z) ≈ H ξ for z = h(x̂ ⊞ ξ): H against a central difference in ξ (float64, incl. 89° pitch)."""
    rng = np.random.default_rng(1000 * case + len(kind))
    prm = _prm()
    prm[PRM["lever_x"]:PRM["lever_x"] + 3] = rng.normal(size=3)
    prm[PRM["gyro_meas_x"]:PRM["gyro_meas_x"] + 3] = rng.normal(size=3)
    x, org = random_state(rng, pitch=np.radians(89.0) if case == 0 else None)
    r = np.array([1.0, 2.0, 3.0]) if kind == "mag_aniso" else np.ones(3)
    if kind == "baro":
        r = r[:1]
    y0, H = innovation_and_H(kind, x, org, prm, h_true(kind, x, prm), r)
    assert np.allclose(y0, 0.0, atol=1e-9)
    eps = 1e-6
    Hn = np.zeros_like(H)
    for j in range(N):
        d = np.zeros(N)
        d[j] = eps
        yp, _ = innovation_and_H(kind, x, org, prm, h_true(kind, retract(x, org, d), prm), r)
        ym, _ = innovation_and_H(kind, x, org, prm, h_true(kind, retract(x, org, -d), prm), r)
        Hn[:, j] = (yp - ym) / (2 * eps)
    err = np.linalg.norm(H - Hn) / max(np.linalg.norm(Hn), 1e-9)
    assert err < 1e-6, (kind, err)


def test_mag_invariant_form_has_constant_attitude_jacobian():
    """y = R̂(z − b̂) − m_n: H_φ = [m_n]× for every state; the hard-iron columns carry R̂."""
    rng = np.random.default_rng(9)
    prm = _prm()
    m = prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3]
    for _ in range(4):
        x, org = random_state(rng)
        _, H = innovation_and_H("mag", x, org, prm, h_true("mag", x, prm), np.ones(3))
        assert np.allclose(H[:, D["att"]], skew(m), atol=1e-15)
        assert np.allclose(H[:, D["mag_bias"]], rot_of(x[L.x["att"]]), atol=1e-12)


# ------------------------------------------------------------------------------------------
# injection and reset
# ------------------------------------------------------------------------------------------
def _inject(x, org, dx, P):
    xk, Pk = x.copy(), P.copy()
    q1, q2, R, J, tmp = np.zeros(4), np.zeros(4), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(9)
    K.inject(xk, dx.copy(), Pk, L.lay, org, q1, q2, R, J, tmp)
    return xk, Pk


@pytest.mark.parametrize("scale", [1e-3, 0.3])
def test_injection_is_left_multiplication_by_exp(scale):
    rng = np.random.default_rng(int(scale * 1000))
    x, org = random_state(rng)
    dx = rng.normal(size=N) * scale
    xk, _ = _inject(x, org, dx, np.eye(N))
    ref = retract(x, org, dx)
    q, qr = xk[L.x["att"]], ref[L.x["att"]]
    assert np.allclose(q * np.sign(q[0] * qr[0]), qr, atol=1e-12)
    mask = np.ones(L.nx, bool)
    mask[L.x["att"]] = False
    assert np.allclose(xk[mask], ref[mask], atol=1e-10)


def test_reset_jacobian_is_the_left_jacobian_of_the_correction():
    """The error about X̂⁺ = Exp(δ)X̂ is ξ' = Log(Exp(ξ)Exp(−δ)) ≈ J_l(δ)(ξ − δ); the kernel uses G = I + ½ad_δ."""
    rng = np.random.default_rng(11)
    x, org = random_state(rng)
    B = rng.normal(size=(N, N))
    P = B @ B.T + np.eye(N)
    for scale in (1e-2, 1e-3):
        dx = rng.normal(size=N) * scale
        _, Pk = _inject(x, org, dx, P)
        ad = np.zeros((9, 9))
        se23.se23_ad(dx[:9], ad)
        G = np.eye(N)
        G[:9, :9] += 0.5 * ad
        assert np.allclose(Pk, G @ P @ G.T, atol=1e-12)
        # numeric Jacobian of ξ ↦ Log(Exp(ξ) Exp(−δ)) at ξ = δ
        Jn = np.zeros((9, 9))
        E_minus = sla.expm(hat(-dx[:9]))
        for j in range(9):
            e = np.zeros(9)
            e[j] = 1e-6
            lp = vee(sla.logm(sla.expm(hat(dx[:9] + e)) @ E_minus).real)
            lm = vee(sla.logm(sla.expm(hat(dx[:9] - e)) @ E_minus).real)
            Jn[:, j] = (lp - lm) / 2e-6
        # first order: G matches the exact J_l(δ) up to O(|δ|²)
        assert np.abs(G[:9, :9] - Jn).max() < 0.2 * np.linalg.norm(dx[:9]) ** 2 + 1e-8


# ------------------------------------------------------------------------------------------
# guards: bad IMU samples and bad measurements leave the state untouched
# ------------------------------------------------------------------------------------------
def _started(dtype=np.float64):
    f = Inekf(EskfConfig(), dtype=dtype)
    a = np.array([0.0, 0.0, -G0])
    for k in range(1, 60):
        f.imu(k * 1000, np.zeros(3), a)
    f.initialise(50_000, a, f.cfg.mag_ned_gauss, np.array([10.0, -5.0, -300.0]), np.array([30.0, 0.0, 0.0]))
    for k in range(60, 400):
        f.imu(k * 1000, np.zeros(3), a)
    return f


@pytest.mark.parametrize("bad", ["nan_gyro", "inf_accel", "huge_gyro", "huge_accel", "time_back"])
def test_bad_imu_rejected_counted_state_unchanged(bad):
    f = _started()
    fb, ib = f._fb.copy(), f._ib.copy()
    g, a = np.zeros(3), np.array([0.0, 0.0, -G0])
    t = 400_000
    if bad == "nan_gyro":
        g[1] = np.nan
    elif bad == "inf_accel":
        a[0] = np.inf
    elif bad == "huge_gyro":
        g[2] = 100.0
    elif bad == "huge_accel":
        a[2] = -1000.0
    else:
        t = 300_000
    assert f.imu(t, g, a) == -1
    key = "n_bad_dt" if bad == "time_back" else "n_bad_imu"
    assert f.counters()[key] == 1
    ib_expect = ib.copy()
    ib_expect[ib[HDR_STRIDE * INEKF_PACK.slot["iv"]] + IV[key]] += 1
    assert np.array_equal(f._fb, fb, equal_nan=True)
    assert np.array_equal(f._ib, ib_expect)


@pytest.mark.parametrize("kind", ["gnss_pos", "gnss_vel", "baro", "mag"])
def test_nonfinite_measurement_rejected_state_untouched(kind):
    f = _started()
    x0, P0 = f.x.copy(), f.P.copy()
    views = K._views(f._fb, f._ib)
    x, xo, acc, prm, vmin, vmax, P, wk, imu_d, mq_z, mq_r, lay, iv, imu_t, mq_t, mq_k, hcols = views
    z = np.zeros(6)
    z[:3] = f.cfg.mag_ned_gauss if kind == "mag" else 0.0
    z[0] = np.nan
    code = K.fuse_one(x, P, prm, lay, acc[K.ACC_ORG:K.ACC_ORG + 3], f.status, wk, hcols, MEAS[kind], 123,
                      z, np.ones(6), vmin, vmax)
    assert code != 0
    assert np.array_equal(f.x, x0) and np.array_equal(f.P, P0)
    rec = f.status[MEAS[kind]]
    assert rec["n_nonfinite"] == 1 and rec["rejected"] and not rec["fused"]


def test_time_jump_is_bridged_and_survivable():
    """A 0.5 s jump: the new sample is not integrated, the gap is bridged with the held sample
    (the aircraft keeps flying), P grows by the manoeuvre noise, and a GNSS fix after it fuses."""
    f = _started()
    a = np.array([0.0, 0.0, -G0])
    t = 400_000 + 500_000
    p_out = np.asarray(f.p_ned_m).copy()
    assert f.imu(t, np.array([0.0, 0.0, 5.0]), a) >= 0       # its own rate is not used
    assert f.counters()["n_bad_dt"] == 1
    assert np.allclose(f.p_ned_m, p_out + np.array([30.0 * 0.5, 0, 0]), atol=0.05)
    assert np.allclose(f.q_nb, [1, 0, 0, 0], atol=1e-6)
    pv_before = f.P[6, 6]
    t_fix = t + 100_000
    p_true = np.array([10.0 + 30.0 * (t_fix - 50_000) * 1e-6, -5.0, -300.0])
    assert f.push("gnss_pos", t_fix, p_true, (1.0, 1.0, 4.0)) == 0
    for k in range(1, 400):
        f.imu(t + k * 1000, np.zeros(3), a)
    assert np.all(np.isfinite(f.P))
    rec = f.status[MEAS["gnss_pos"]]
    assert rec["n_fused"] == 1 and rec["n_rejected"] == 0
    assert f.P[6, 6] < pv_before + 1.0


# ------------------------------------------------------------------------------------------
# closed loop on exact kinematics: level flight, roll-in, constant-rate turn
# ------------------------------------------------------------------------------------------
def _truth_and_sensors(seed, duration_s=70.0, dt=0.001):
    """Exact truth for piecewise-constant body rate and specific force (one sample per 1 ms tick)."""
    rng = np.random.default_rng(seed)
    n = int(round(duration_s / dt))
    gvec = np.array([0.0, 0.0, G0])
    V, bank = 30.0, np.radians(20.0)
    yaw_rate = G0 * np.tan(bank) / V
    R = Rotation.from_euler("ZYX", [0.3, 0.0, 0.0]).as_matrix()
    v = R @ np.array([V, 0.0, 0.0])
    p = np.array([100.0, -50.0, -300.0])
    Rs, vs, ps = np.zeros((n + 1, 3, 3)), np.zeros((n + 1, 3)), np.zeros((n + 1, 3))
    ws, fs = np.zeros((n, 3)), np.zeros((n, 3))
    Rs[0], vs[0], ps[0] = R, v, p
    t_roll0, t_roll1 = 10.0, 12.0
    turn = None
    Ycache = {}
    for k in range(n):
        t = k * dt
        if t < t_roll0:
            w, f = np.zeros(3), np.array([0.0, 0.0, -G0])
        elif t < t_roll1:
            phi_mid = bank * (t + 0.5 * dt - t_roll0) / (t_roll1 - t_roll0)
            w, f = np.array([bank / (t_roll1 - t_roll0), 0.0, 0.0]), np.array([0.0, 0.0, -G0 / np.cos(phi_mid)])
        else:
            if turn is None:
                turn = (R.T @ np.array([0.0, 0.0, yaw_rate]), R.T @ (np.cross([0.0, 0.0, yaw_rate], v) - gvec))
            w, f = turn
        key = (tuple(w), tuple(f))
        if key not in Ycache:
            Xi = np.zeros((5, 5))
            Xi[:3, :3] = skew(w)
            Xi[:3, 3] = f
            Xi[3, 4] = 1.0
            Ycache = {key: sla.expm(Xi * dt)} if len(Ycache) > 4 else {**Ycache, key: sla.expm(Xi * dt)}
        Y = Ycache[key]
        p = p + v * dt + R @ Y[:3, 4] + 0.5 * gvec * dt * dt
        v = v + R @ Y[:3, 3] + gvec * dt
        R = R @ Y[:3, :3]
        Rs[k + 1], vs[k + 1], ps[k + 1] = R, v, p
        ws[k], fs[k] = w, f
    cfg = EskfConfig()
    bg = rng.normal(0, 0.1 * DEG, 3)
    ba = rng.normal(0, 0.02 * G0, 3)
    hard = rng.normal(0, 0.02, 3)
    sg, sa = cfg.gyro_noise / np.sqrt(dt), cfg.accel_noise / np.sqrt(dt)
    gyro = ws + bg + rng.normal(0, sg, (n, 3))
    accel = fs + ba + rng.normal(0, sa, (n, 3))
    m_ned = np.array(cfg.mag_ned_gauss)
    truth = {"R": Rs, "v": vs, "p": ps}
    meas = {"gyro": gyro, "accel": accel, "hard": hard, "m_ned": m_ned, "rng": rng, "cfg": cfg}
    return truth, meas


def _closed_loop(dtype, duration_s=70.0, seed=5):
    truth, s = _truth_and_sensors(seed, duration_s)
    cfg, rng = s["cfg"], s["rng"]
    f = Inekf(cfg, dtype=dtype)
    gnss_sig = np.array([0.5, 0.5, 1.0])
    lat_us = 120_000
    pending = []                      # GNSS fixes in flight: (arrival_us, sample_us, p, v)
    acc_sum, acc_n, mag_last, baro0 = np.zeros(3), 0, None, 20.0
    baro_last = baro_off = 0.0
    n = len(s["gyro"])
    err_att, err_pos, t_eval = [], [], []
    for k in range(n):
        t_us = (k + 1) * 1000                         # sample k covers (t − 1 ms, t]
        f.imu(t_us, s["gyro"][k], s["accel"][k])
        if not f.initialised:
            acc_sum += s["accel"][k]
            acc_n += 1
        R, p, v = truth["R"][k + 1], truth["p"][k + 1], truth["v"][k + 1]
        if t_us % 20_000 == 0:                        # mag and baro at 50 Hz
            m = R.T @ s["m_ned"] + s["hard"] + rng.normal(0, cfg.mag_noise_gauss, 3)
            b = -p[2] + baro0 + rng.normal(0, cfg.baro_noise_m)
            if f.initialised:
                f.push("mag", t_us, m, (cfg.mag_noise_gauss ** 2,) * 3)
                f.push("baro", t_us, (b - baro_off,), (cfg.baro_noise_m ** 2,))
            else:
                mag_last, baro_last = m, b
        if t_us % 200_000 == 0:                       # GNSS at 5 Hz, delivered 120 ms late
            pending.append((t_us + lat_us, t_us, p + rng.normal(0, 1, 3) * gnss_sig, v + rng.normal(0, 0.05, 3)))
        while pending and pending[0][0] <= t_us:
            _, ts, gp, gv = pending.pop(0)
            if f.initialised:
                f.push("gnss_pos", ts, gp, gnss_sig ** 2)
                f.push("gnss_vel", ts, gv, (0.05 ** 2,) * 3)
            elif acc_n >= 200 and mag_last is not None:
                f.initialise(ts, acc_sum / acc_n, mag_last, gp, gv, gnss_sigma=tuple(gnss_sig), baro_from_gnss=True)
                baro_off = baro_last + gp[2]
        if f.initialised and t_us % 10_000 == 0:
            Re = rot_of(np.asarray(f.q_nb, float))
            err_att.append(np.degrees(np.linalg.norm(Rotation.from_matrix(Re @ R.T).as_rotvec())))
            err_pos.append(np.asarray(f.p_ned_m, float) - p)
            t_eval.append(t_us * 1e-6)
    return f, np.array(t_eval), np.array(err_att), np.array(err_pos)


def test_closed_loop_turn_float64():
    f, t, ea, ep = _closed_loop(np.float64)
    sel = t > 30.0                                    # after a heading change of > 180°
    assert ea[sel].max() < 0.5, ea[sel].max()
    horiz = np.sqrt(np.mean(ep[sel, 0] ** 2 + ep[sel, 1] ** 2))
    assert horiz < 1.0, horiz                         # GNSS white noise 0.5 m per axis
    assert np.sqrt(np.mean(ep[sel, 2] ** 2)) < 1.5
    c = f.counters()
    assert c["n_meas_late"] == 0 and c["n_bad_imu"] == 0 and c["n_imu_overflow"] == 0
    st = f.status
    for kind in ("gnss_pos", "gnss_vel", "baro", "mag"):
        rec = st[MEAS[kind]]
        assert rec["n_fused"] > 0 and rec["n_rejected"] == 0
    # delayed fusion: the last GNSS fix was fused at its own sample time (a 200 ms grid)
    assert st[MEAS["gnss_pos"]]["t_fused_us"] % 200_000 == 0
    # mean NIS near the measurement dimension (consistency, loose)
    for kind, m in (("gnss_pos", 3), ("mag", 3)):
        rec = st[MEAS[kind]]
        assert 0.3 * m < rec["nis_sum"] / rec["n_fused"] < 3.0 * m
    P = np.asarray(f.covariance)
    assert np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)
    Pn = f.covariance_nav()
    assert np.all(np.linalg.eigvalsh(Pn) > 0)


# ------------------------------------------------------------------------------------------
# float32
# ------------------------------------------------------------------------------------------
def test_float32_kernels_take_float32_and_track():
    f, t, ea, ep = _closed_loop(np.float32, duration_s=40.0)
    assert f._fb.dtype == np.float32
    for kern in (K.inekf_step, K.inekf_resume, K.inekf_push):
        assert any(s[0].dtype.name == "float32" for s in kern.signatures), kern.signatures
    q = np.asarray(f.q_nb, np.float64)
    assert abs(np.linalg.norm(q) - 1) < 1e-5
    assert np.all(np.isfinite(f.P)) and np.all(np.linalg.eigvalsh(f.P.astype(np.float64)) > 0)
    sel = t > 30.0
    assert ea[sel].max() < 0.5
    assert np.sqrt(np.mean(ep[sel, 0] ** 2 + ep[sel, 1] ** 2)) < 1.0


DOUBLE_ARITH = re.compile(r"= (fadd|fsub|fmul|fdiv|fneg|frem)(?: [a-z]+)* double|@llvm\.[a-z]+\.f64")


def _float32_ir(kernel, *args):
    """LLVM IR of ``kernel`` for these float32 arguments, callees included.

    Code loaded from numba's cache cannot be inspected; then an uncached copy is compiled.
    """
    kernel(*args)
    sig = [s for s in kernel.signatures if s[0].dtype.name == "float32"][-1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ir = kernel.inspect_llvm(sig)
    if len(ir) < 10_000:
        fresh = njit(kernel.py_func)
        fresh(*args)
        ir = fresh.inspect_llvm(fresh.signatures[0])
    return ir


def test_float32_ir_has_no_float64_arithmetic():
    """float32 IR of the two entry points (every callee linked in): no double arithmetic.

    (numba's reshape size check compares integer sizes as doubles: a comparison, not arithmetic.)
    """
    f = _started(np.float32)
    ir = _float32_ir(K.inekf_step, f._fb, f._ib, 1_000_000, np.zeros(3, np.float32),
                     np.array([0, 0, -G0], np.float32))
    assert len(ir) > 10_000 and DOUBLE_ARITH.findall(ir) == []
    f.push("mag", 1_000_000, f.cfg.mag_ned_gauss, (1e-4,) * 3)
    ir = _float32_ir(K.inekf_resume, f._fb, f._ib, f.status)
    assert len(ir) > 10_000 and DOUBLE_ARITH.findall(ir) == []


# ------------------------------------------------------------------------------------------
# no allocation in the loop
# ------------------------------------------------------------------------------------------
_ALLOC_SCRIPT = r"""
import numpy as np
from numba import njit
from numba.core.runtime import rtsys
from estimator.inekf import kernels as K
from estimator.inekf.filter import Inekf

@njit
def loop(fb, ib, st, t0, n, g, a, z, r):
    for k in range(n):
        t = t0 + 1000 * k
        if k % 20 == 0:
            K.inekf_push(fb, ib, 2, t, z, r, 1)          # baro
            K.inekf_push(fb, ib, 3, t, z, r, 3)          # mag
        if k % 200 == 0:
            K.inekf_push(fb, ib, 0, t, z, r, 3)          # gnss_pos
        if K.inekf_step(fb, ib, t, g, a) == K.FUSION_DUE:
            K.inekf_resume(fb, ib, st)

f = Inekf()
a = np.array([0.0, 0.0, -9.80665])
for k in range(1, 60):
    f.imu(k * 1000, np.zeros(3), a)
f.initialise(50_000, a, f.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
g = np.zeros(3)
z = np.zeros(6); z[:3] = f.cfg.mag_ned_gauss
r = np.ones(6) * 1e-2
loop(f._fb, f._ib, f.status, 60_000, 10, g, a, z, r)          # compile
s0 = rtsys.get_allocation_stats()
loop(f._fb, f._ib, f.status, 100_000, 10, g, a, z, r)
s1 = rtsys.get_allocation_stats()
loop(f._fb, f._ib, f.status, 200_000, 10_000, g, a, z, r)
s2 = rtsys.get_allocation_stats()
print(s1.alloc - s0.alloc, s2.alloc - s1.alloc, int(f.status["n_fused"].sum()))
"""


def test_no_allocation_in_the_loop():
    """numba's NRT allocation count is the same for 10 and 10 000 predict+fuse steps."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_NRT_STATS="1")
    out = subprocess.run([sys.executable, "-c", _ALLOC_SCRIPT], capture_output=True, text=True, env=env,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), timeout=600)
    assert out.returncode == 0, out.stderr
    a10, a10k, nfused = (int(v) for v in out.stdout.split()[-3:])
    assert nfused > 500
    assert a10 == a10k, (a10, a10k)


def test_packed_buffer_views_are_consistent():
    """Named views of the Python class and the kernels' carving agree; the covariance-path carve
    (``_cov_work``) is the same memory as the general one (``_work``)."""
    f = Inekf()
    x, xo, acc, prm, vmin, vmax, P, wk, imu_d, mq_z, mq_r, lay, iv, imu_t, mq_t, mq_k, hcols = K._views(f._fb, f._ib)
    for a, b in ((x, f.x), (xo, f.xo), (acc, f.acc), (prm, f.prm), (vmin, f.var_min), (vmax, f.var_max), (P, f.P),
                 (imu_d, f.imu_d), (mq_z, f.mq_z), (mq_r, f.mq_r), (lay, f.lay), (iv, f.iv), (imu_t, f.imu_t),
                 (mq_t, f.mq_t), (mq_k, f.mq_k)):
        assert np.shares_memory(a, b) and a.shape == b.shape
    wk[:] = np.arange(wk.size)
    full = dict(zip("S G HP Kt Bt u y Hc dx R q1 q2 J tmp Tr C M".split(), K._work(wk, N), strict=True))
    for name, arr in zip("R q1 q2 Tr C M".split(), K._cov_work(wk, N), strict=True):
        assert np.array_equal(arr, full[name]), name
    assert K.frozen_constants() == K.live_constants()
