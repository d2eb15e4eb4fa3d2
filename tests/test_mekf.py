"""MEKF (attitude + gyro bias, right error q = q̂ ⊗ Exp(δθ)): Jacobians, error dynamics, accuracy on
synthetic truth (static, rotating, coordinated turn), float32 vs float64, bad-sample guards, delayed
fusion. Truth is generated here with exact kinematics (scipy Rotation, converted at the boundary).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation as Rot

from estimator.core.layout import eskf_layout, mekf_layout
from estimator.core.params import MPRM, PRM, new_mekf_params, new_params
from estimator.core.so3 import euler_to_quat, quat_exp, quat_log, quat_mul
from estimator.core.status import FUSE_REJECT_ACCEL_NORM, FUSE_REJECT_NONFINITE, MEAS
from estimator.mekf import kernels as K
from estimator.mekf.filter import Mekf, MekfConfig, mekf_accel_bias_layout
from estimator.models.gravity import gravity_model
from estimator.models.heading import heading_model, mag_heading_model
from estimator.models.mag import mag_model

G = 9.80665
M_N = np.array([0.215, 0.014, 0.433])
DEG = np.pi / 180


# ------------------------------------------------------------------------------------------------
# helpers: manifold ⊞ / ⊟ and truth generation
# ------------------------------------------------------------------------------------------------
def boxplus(x, dx, L):
    out = x.copy()
    a = L.x["att"]
    dq, q = np.zeros(4), np.zeros(4)
    quat_exp(*dx[L.dx["att"]], dq)
    quat_mul(x[a], dq, q)
    out[a] = q
    for b in L.blocks:
        if b.name != "att" and b.ndx:
            out[L.x[b.name]] += dx[L.dx[b.name]]
    return out


def boxminus(x1, x0, L):
    """x1 ⊟ x0 = Log(q0⁻¹ q1), b1 − b0 (MEKF layout)."""
    a, g = L.x["att"], L.x["gyro_bias"]
    q0i = x0[a] * np.array([1, -1, -1, -1])
    dq, v = np.zeros(4), np.zeros(3)
    quat_mul(q0i, x1[a], dq)
    quat_log(dq, v)
    return np.concatenate([v, x1[g] - x0[g]])


def wxyz(r: Rot) -> np.ndarray:
    q = r.as_quat()
    return np.column_stack([q[:, 3], q[:, :3]])


def euler_deg(q_wxyz) -> np.ndarray:
    """(roll, pitch, yaw) in degrees, rows, ZYX."""
    r = Rot.from_quat(np.column_stack([q_wxyz[:, 1:], q_wxyz[:, :1]]))
    return np.degrees(r.as_euler("ZYX")[:, ::-1])


def nav_tilt_err_deg(q_est, q_true) -> np.ndarray:
    """Rotation error Log(R_true R̂ᵀ) in NED, degrees: columns 0-1 are the tilt error (N, E axes)."""
    re = Rot.from_quat(np.column_stack([q_est[:, 1:], q_est[:, :1]]))
    rt = Rot.from_quat(np.column_stack([q_true[:, 1:], q_true[:, :1]]))
    return np.degrees((rt * re.inv()).as_rotvec())


def constant_rate(T_s, omega_b, euler0, bias, seed, gyro_sigma=1.5e-3, accel_sigma=0.02, mag_sigma=0.002):
    """Rotation at a constant body rate about a fixed point: q(t) = q0 ⊗ Exp(ω t), 1 kHz."""
    rng = np.random.default_rng(seed)
    n = int(T_s * 1000)
    t_us = np.arange(1, n + 1, dtype=np.int64) * 1000
    r = Rot.from_euler("ZYX", np.asarray(euler0)[::-1]) * Rot.from_rotvec(np.outer(t_us * 1e-6, omega_b))
    f = r.inv().apply([0.0, 0.0, -G]) + rng.normal(0, accel_sigma, (n, 3))
    m = r.inv().apply(M_N) + rng.normal(0, mag_sigma, (n, 3))
    g = np.tile(omega_b, (n, 1)) + bias + rng.normal(0, gyro_sigma, (n, 3))
    return t_us, g, f, m, wxyz(r)


def coordinated_turn(T_s=60.0, V=50.0, bank_deg=30.0, t_in=10.0, t_ramp=3.0, bias=(0.0, 0.0, 0.0), seed=0,
                     gyro_sigma=1.5e-3, accel_sigma=0.02):
    """Level flight at V, rolling into a coordinated turn: φ ramps to ``bank_deg``, ψ̇ = g tan φ / V.

    The gyro sample is the exact mean body rate over each 1 ms interval (Log of the increment), the
    specific force f_b = Rᵀ(a_n − g_n) with the centripetal a_n: it stays along body z.
    """
    rng = np.random.default_rng(seed)
    n = int(T_s * 1000)
    t_us = np.arange(0, n + 1, dtype=np.int64) * 1000
    ts = t_us * 1e-6
    ramp = np.clip((ts - t_in) / t_ramp, 0, 1)
    phi = np.radians(bank_deg) * 0.5 * (1 - np.cos(np.pi * ramp))
    psid = G * np.tan(phi) / V
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (psid[1:] + psid[:-1]) * 1e-3)])
    r = Rot.from_euler("ZYX", np.column_stack([psi, np.zeros_like(psi), phi]))
    a_n = np.column_stack([-V * psid * np.sin(psi), V * psid * np.cos(psi), np.zeros_like(psi)])
    f = r.inv().apply(a_n - [0.0, 0.0, G])
    g = (r[:-1].inv() * r[1:]).as_rotvec() / 1e-3 + np.asarray(bias) + rng.normal(0, gyro_sigma, (n, 3))
    f = f[1:] + rng.normal(0, accel_sigma, (n, 3))
    return dict(t=t_us[1:], g=g, f=f, q=wxyz(r)[1:], a_n=a_n[1:], psi=psi[1:], phi=phi[1:], V=V)


# ------------------------------------------------------------------------------------------------
# Jacobians
# ------------------------------------------------------------------------------------------------
def _h_and_H(model, x, L, prm):
    y, Hc, hcols, R = np.zeros(6), np.zeros((6, 12)), np.zeros(12, np.int64), np.zeros((3, 3))
    m, nh = model(x, L.lay, prm, np.zeros(6), y, Hc, hcols, R)
    H = np.zeros((m, L.ndx))
    for c in range(nh):
        H[:, hcols[c]] += Hc[:m, c]
    return -y[:m].copy(), H


def _random_state(rng, L, pitch):
    x = np.zeros(L.nx)
    q = np.zeros(4)
    euler_to_quat(rng.uniform(-3, 3), pitch, rng.uniform(-3, 3), q)
    x[L.x["att"]] = q
    for b in L.blocks:
        if b.name != "att":
            x[L.x[b.name]] = rng.normal(size=b.nx) * 0.1
    return x


def _numeric_H(model, x, L, prm, wrap=False, eps=1e-6):
    Hn = None
    for j in range(L.ndx):
        d = np.zeros(L.ndx)
        d[j] = eps
        hp, _ = _h_and_H(model, boxplus(x, d, L), L, prm)
        hm, _ = _h_and_H(model, boxplus(x, -d, L), L, prm)
        diff = hp - hm
        if wrap:
            diff = (diff + np.pi) % (2 * np.pi) - np.pi
        col = diff / (2 * eps)
        Hn = col[:, None] if Hn is None else np.column_stack([Hn, col])
    return Hn


CASES = range(6)


def _pitch(case, rng):
    return np.radians(89.0) if case == 0 else (np.radians(-89.0) if case == 1 else rng.uniform(-1.4, 1.4))


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("kin", ["none", "a_ned", "v_body"])
@pytest.mark.parametrize("layout", ["mekf", "mekf_ba"])
def test_gravity_jacobian_matches_numeric(case, kin, layout):
    rng = np.random.default_rng(100 + case)
    L = mekf_layout() if layout == "mekf" else mekf_accel_bias_layout()
    prm = new_mekf_params(np.float64)
    prm[PRM["gravity"]] = G
    prm[PRM["gyro_meas_x"]:PRM["gyro_meas_x"] + 3] = rng.normal(size=3)
    if kin == "a_ned":
        prm[MPRM["grav_a_n_x"]:MPRM["grav_a_n_x"] + 3] = rng.normal(size=3) * 3
    if kin == "v_body":
        prm[MPRM["grav_v_b_x"]:MPRM["grav_v_b_x"] + 3] = rng.normal(size=3) * 30
    x = _random_state(rng, L, _pitch(case, rng))
    h, H = _h_and_H(gravity_model, x, L, prm)
    Hn = _numeric_H(gravity_model, x, L, prm)
    err = np.linalg.norm(H - Hn) / max(np.linalg.norm(Hn), 1e-9)
    assert err < 1e-6, err
    if kin == "none" and layout == "mekf":       # plain tilt model: h = Rᵀ(−g_n), ‖h‖ = g
        assert np.linalg.norm(h) == pytest.approx(G, rel=1e-12)
    if layout == "mekf_ba":                      # + b_a: ∂h/∂δb_a = I
        assert np.array_equal(H[:, L.dx["accel_bias"]], np.eye(3))


@pytest.mark.parametrize("case", CASES)
def test_mag_jacobian_on_the_mekf_layout_matches_numeric(case):
    rng = np.random.default_rng(200 + case)
    L = mekf_layout()
    prm = new_mekf_params(np.float64)
    prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] = M_N
    x = _random_state(rng, L, _pitch(case, rng))
    _, H = _h_and_H(mag_model, x, L, prm)
    Hn = _numeric_H(mag_model, x, L, prm)
    assert np.linalg.norm(H - Hn) / max(np.linalg.norm(Hn), 1e-9) < 1e-6


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("layout", ["mekf", "eskf", "eskf15"])
def test_heading_jacobian_matches_numeric(case, layout):
    rng = np.random.default_rng(300 + case)
    L = mekf_layout() if layout == "mekf" else eskf_layout(layout)
    prm = new_mekf_params(np.float64) if layout == "mekf" else new_params(np.float64)
    x = _random_state(rng, L, _pitch(case, rng))
    h, H = _h_and_H(heading_model, x, L, prm)
    q = x[L.x["att"]]
    yaw = Rot.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX")[0]
    assert (h[0] - yaw + np.pi) % (2 * np.pi) - np.pi == pytest.approx(0.0, abs=1e-9)
    Hn = _numeric_H(heading_model, x, L, prm, wrap=True)
    assert np.linalg.norm(H - Hn) / max(np.linalg.norm(Hn), 1e-9) < 1e-6
    assert np.count_nonzero(H[0, 3:]) == 0          # touches the attitude block only


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("layout", ["mekf", "eskf"])
def test_mag_heading_jacobian_matches_numeric(case, layout):
    rng = np.random.default_rng(350 + case)
    L = mekf_layout() if layout == "mekf" else eskf_layout(layout)
    prm = new_mekf_params(np.float64) if layout == "mekf" else new_params(np.float64)
    prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] = M_N
    x = _random_state(rng, L, _pitch(case, rng))
    m_b = rng.normal(size=3) * 0.3

    def h_H(xx):
        y, Hc, hcols, R = np.zeros(6), np.zeros((6, 12)), np.zeros(12, np.int64), np.zeros((3, 3))
        z = np.zeros(6)
        z[:3] = m_b
        mag_heading_model(xx, L.lay, prm, z, y, Hc, hcols, R)
        H = np.zeros((1, L.ndx))
        H[0, hcols[:3]] = Hc[0, :3]
        return -y[:1].copy(), H

    _, H = h_H(x)
    Hn = np.zeros_like(H)
    for j in range(L.ndx):
        d = np.zeros(L.ndx)
        d[j] = 1e-6
        diff = h_H(boxplus(x, d, L))[0] - h_H(boxplus(x, -d, L))[0]
        Hn[:, j] = ((diff + np.pi) % (2 * np.pi) - np.pi) / 2e-6
    assert np.linalg.norm(H - Hn) / max(np.linalg.norm(Hn), 1e-9) < 1e-6


def test_mag_heading_of_a_true_field_is_zero_and_yaw_moves_it_one_for_one():
    L = mekf_layout()
    prm = new_mekf_params(np.float64)
    prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] = M_N
    r = Rot.from_euler("ZYX", [0.7, 0.3, -0.4])
    x = np.zeros(L.nx)
    x[:4] = np.r_[r.as_quat()[3], r.as_quat()[:3]]
    z = np.zeros(6)
    z[:3] = r.inv().apply(M_N)
    y, Hc, hcols, R = np.zeros(6), np.zeros((6, 12)), np.zeros(12, np.int64), np.zeros((3, 3))
    mag_heading_model(x, L.lay, prm, z, y, Hc, hcols, R)
    assert y[0] == pytest.approx(0.0, abs=1e-12)
    r2 = Rot.from_euler("ZYX", [0.7 + 0.01, 0.3, -0.4])           # true yaw 0.01 rad further
    z[:3] = r2.inv().apply(M_N)
    mag_heading_model(x, L.lay, prm, z, y, Hc, hcols, R)
    assert y[0] == pytest.approx(0.01, rel=1e-3)


def test_heading_is_rejected_at_90_deg_pitch():
    L = mekf_layout()
    x = np.zeros(L.nx)
    q = np.zeros(4)
    euler_to_quat(0.3, np.pi / 2, 0.2, q)
    x[L.x["att"]] = q
    y, Hc, hcols, R = np.zeros(6), np.zeros((6, 12)), np.zeros(12, np.int64), np.zeros((3, 3))
    heading_model(x, L.lay, new_mekf_params(np.float64), np.zeros(6), y, Hc, hcols, R)
    assert np.isnan(y[0])          # the shared update turns this into FUSE_REJECT_NONFINITE


# ------------------------------------------------------------------------------------------------
# error dynamics and discrete propagation
# ------------------------------------------------------------------------------------------------
def _flow(x, L, omega_m, n, tau):
    """Exact flow over τ with constant inputs: q ⊗ Exp((ω_m − b − n_g)τ − ½ n_bg τ²), b + n_bg τ."""
    a, g = L.x["att"], L.x["gyro_bias"]
    b = x[g]
    phi = (omega_m - b - n[:3]) * tau - 0.5 * n[3:] * tau * tau
    out = x.copy()
    dq, q = np.zeros(4), np.zeros(4)
    quat_exp(*phi, dq)
    quat_mul(x[a], dq, q)
    out[a] = q
    out[g] = b + n[3:] * tau
    return out


def _ddtau(fun, tau=1e-3):
    """d/dτ at 0, five-point stencil (truncation O(τ⁴))."""
    return (-fun(2 * tau) + 8 * fun(tau) - 8 * fun(-tau) + fun(-2 * tau)) / (12 * tau)


@pytest.mark.parametrize("case", CASES)
def test_error_dynamics_A_and_G_match_numeric(case):
    rng = np.random.default_rng(400 + case)
    L = mekf_layout()
    x = _random_state(rng, L, _pitch(case, rng))
    omega_m = rng.normal(size=3)
    A, Gm = np.zeros((6, 6)), np.zeros((6, 6))
    K.mekf_error_dynamics(x, L.lay, *omega_m, A, Gm)
    z6 = np.zeros(6)
    eps = 1e-4
    An, Gn = np.zeros((6, 6)), np.zeros((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps

        def dx_dot(s, d=d):
            xt = boxplus(x, s * d, L)
            return _ddtau(lambda tau, xt=xt: boxminus(_flow(xt, L, omega_m, z6, tau), _flow(x, L, omega_m, z6, tau), L))

        An[:, j] = (dx_dot(1.0) - dx_dot(-1.0)) / (2 * eps)

        def dn_dot(s, d=d):
            return _ddtau(lambda tau: boxminus(_flow(x, L, omega_m, s * d, tau), _flow(x, L, omega_m, z6, tau), L))

        Gn[:, j] = (dn_dot(1.0) - dn_dot(-1.0)) / (2 * eps)
    assert np.linalg.norm(A - An) / max(np.linalg.norm(An), 1e-9) < 1e-6
    assert np.linalg.norm(Gm - Gn) / max(np.linalg.norm(Gn), 1e-9) < 1e-6


@pytest.mark.parametrize("case", range(3))
@pytest.mark.parametrize("layout", ["mekf", "mekf_ba"])
def test_sparse_cov_predict_equals_expm_propagation(case, layout):
    """P ← F P Fᵀ written out by blocks equals expm(A Δt) P expm(A Δt)ᵀ up to the O(|ω|Δt²) of
    F_θb ≈ −I Δt, and adds Q_d = diag(σ_g², σ_bg² [, σ_ba²])·Δt."""
    rng = np.random.default_rng(500 + case)
    L = mekf_layout() if layout == "mekf" else mekf_accel_bias_layout()
    n = L.ndx
    x = _random_state(rng, L, _pitch(case, rng))
    omega_m = rng.normal(size=3)
    dt = 1e-3
    M = rng.normal(size=(n, n))
    P0 = M @ M.T * 1e-4 + np.eye(n) * 1e-5
    A, Gm = np.zeros((n, n)), np.zeros((n, n))
    K.mekf_error_dynamics(x, L.lay, *omega_m, A, Gm)
    F = expm(A * dt)
    w = omega_m - x[L.x["gyro_bias"]]
    D = np.zeros((3, 3))
    D[:] = Rot.from_rotvec(w * dt).as_matrix()
    P = P0.copy()
    qg, qb, qa = 1e-8, 1e-10, 1e-9
    K.mekf_cov_predict(P, L.lay, D, np.zeros((3, 3)), np.zeros((3, 3)), dt, qg * dt, qb * dt, qa * dt)
    ref = F @ P0 @ F.T + np.diag(([qg * dt] * 3 + [qb * dt] * 3 + [qa * dt] * 3)[:n])
    assert np.allclose(P, P.T, atol=0)
    rel = np.linalg.norm(P - ref) / np.linalg.norm(ref)
    assert rel < 5e-6 * (1 + np.linalg.norm(w)), rel


# ------------------------------------------------------------------------------------------------
# accuracy on synthetic truth
# ------------------------------------------------------------------------------------------------
def _run_with_mag(t, g, f, m, heading: bool, dtype=np.float64, cfg=None, n_init=200, mag_every=20):
    F = Mekf(cfg or MekfConfig(), dtype)
    F.run_batch(t[:n_init], g[:n_init], f[:n_init])
    F.push("mag", int(t[n_init - 1]), m[n_init - 1], 0.002 ** 2)     # remembered for the heading at init
    F.initialise()
    q = np.zeros((len(t), 4), dtype)
    k = n_init
    while k < len(t):
        e = min(k + mag_every, len(t))
        F.run_batch(t[k:e], g[k:e], f[k:e], q[k:e])
        if heading:                                        # magnetic heading from the raw field
            F.push("heading", int(t[e - 1]), m[e - 1], (0.5 * DEG) ** 2)
        else:
            F.push("mag", int(t[e - 1]), m[e - 1], 0.002 ** 2)
        k = e
    return F, q


@pytest.mark.parametrize("motion,heading", [("static", False), ("static", True), ("rotating", False),
                                            ("rotating", True)])
def test_static_and_rotating_truth_tilt_and_gyro_bias_converge(motion, heading):
    bias = np.radians([0.3, -0.2, 0.4])
    omega = np.zeros(3) if motion == "static" else np.array([0.20, -0.15, 0.30])
    t, g, f, m, q_true = constant_rate(60.0, omega, np.radians([10.0, -5.0, 40.0]), bias, seed=7)
    F, q = _run_with_mag(t, g, f, m, heading)
    late = slice(30_000, None)
    err = nav_tilt_err_deg(q[late].astype(float), q_true[late])
    assert np.abs(err[:, :2]).max() < 0.5, np.abs(err[:, :2]).max()        # roll/pitch (tilt) error
    assert np.abs(err[:, 2]).max() < 2.0                                   # heading
    b_err = np.degrees(np.asarray(F.gyro_bias_rps) - bias)
    assert np.abs(b_err).max() < 0.05, b_err                               # °/s, from 0.5 °/s prior
    assert F.status[MEAS["gravity"]]["n_fused"] > 5000
    kind = "heading" if heading else "mag"
    assert F.status[MEAS[kind]]["n_fused"] > 2500


def _run_turn(sim, cfg, mode, dtype=np.float64):
    t, g, f = sim["t"], sim["g"], sim["f"]
    F = Mekf(cfg, dtype)
    n0 = 500
    F.run_batch(t[:n0], g[:n0], f[:n0])
    F.initialise(heading_rad=sim["psi"][n0 - 1])
    q = np.zeros((len(t), 4), dtype)
    rng = np.random.default_rng(5)
    k = n0
    while k < len(t):                         # 10 Hz heading and kinematic input, IMU in between
        e = min(k + 100, len(t))
        tk = int(t[k - 1])
        if mode == "a_ned":
            F.set_kinematic_accel(sim["a_n"][k - 1], tk)          # e.g. from GNSS velocity
        elif mode == "v_body":
            F.set_body_velocity((sim["V"], 0.0, 0.0), tk)         # e.g. true airspeed along body x
        F.push("heading", tk, [sim["psi"][k - 1] + rng.normal(0, 0.5 * DEG)], (0.5 * DEG) ** 2)
        F.run_batch(t[k:e], g[k:e], f[k:e], q[k:e])
        k = e
    roll_err = euler_deg(q[n0:].astype(float))[:, 0] - np.degrees(sim["phi"][n0:])
    return F, roll_err, t[n0:] * 1e-6


@pytest.fixture(scope="module")
def turn():
    return coordinated_turn(bias=np.radians([0.1, -0.1, 0.05]))


def test_coordinated_turn_specific_force_stays_along_body_z(turn):
    f = turn["f"][-1]
    assert abs(f[0]) < 0.1 and abs(f[1]) < 0.1
    assert np.linalg.norm(f) == pytest.approx(G / np.cos(30 * DEG), rel=1e-2)


def test_coordinated_turn_without_compensation_drifts_toward_wings_level(turn):
    F, roll_err, ts = _run_turn(turn, MekfConfig(accel_norm_gate_mps2=0.0), None)
    # the true bank is +30°: a negative roll error is a bank estimate closer to wings-level
    assert roll_err.min() < -3.0, roll_err.min()
    assert roll_err[(ts > 12) & (ts < 25)].mean() < -2.0      # and it stays there (bias corrupted too)


@pytest.mark.parametrize("mode", ["a_ned", "v_body"])
def test_coordinated_turn_with_kinematic_compensation_stays_within_1_deg(turn, mode):
    F, roll_err, ts = _run_turn(turn, MekfConfig(), mode)
    assert np.abs(roll_err[ts > 5]).max() < 1.0, np.abs(roll_err[ts > 5]).max()   # through roll-in and turn
    assert F.counters()["n_grav_norm_gated"] == 0
    assert F.counters()["n_kin_stale"] == 0


def test_norm_gate_refuses_the_uncompensated_turn_and_says_so(turn):
    F, roll_err, ts = _run_turn(turn, MekfConfig(), None)
    st = F.status[MEAS["gravity"]]
    assert F.counters()["n_grav_norm_gated"] > 4000            # ‖f‖ = 1.155 g through the turn
    assert st["flags"] == FUSE_REJECT_ACCEL_NORM and st["rejected"]
    # what the gate cannot do: below 1.1 g (bank < 24.6°) the roll-in is fused uncompensated, so the
    # error it lets through is that of the ungated filter; compensation is the remedy (see above)
    _, roll_ungated, _ = _run_turn(turn, MekfConfig(accel_norm_gate_mps2=0.0), None)
    assert np.abs(roll_err).max() <= np.abs(roll_ungated).max() + 0.1


def test_stale_kinematic_input_is_not_used(turn):
    F = Mekf(MekfConfig(kin_timeout_us=200_000))
    F.run_batch(turn["t"][:500], turn["g"][:500], turn["f"][:500])
    F.initialise(heading_rad=0.0)
    F.set_kinematic_accel((0.0, 3.0, 0.0), int(turn["t"][499]))
    F.run_batch(turn["t"][500:1000], turn["g"][500:1000], turn["f"][500:1000])
    assert F.counters()["n_kin_stale"] > 0


# ------------------------------------------------------------------------------------------------
# regression: the SITL cruise (c172x at 100 kt, a 120° turn at 30° bank, default sensor profile) on
# exact synthetic kinematics, driven as firmware_sim/estimator_task.py drives the filter
# ------------------------------------------------------------------------------------------------
CRUISE_BG = np.radians([0.08, -0.16, 0.13])      # gyro turn-on bias, rad/s (profile: 0.1°/s 1-σ)
CRUISE_BA = np.array([0.25, -0.15, 0.15])        # accelerometer bias, m/s² (profile: 20 mg 1-σ)
CRUISE_HARD = np.array([0.02, -0.02, 0.02])      # hard iron, gauss (profile: 20 mG 1-σ)
FW_MAG_VAR = 0.005 ** 2 + 0.03 ** 2              # estimator_task: mag noise + the hard iron as noise
FW_HEADING_VAR = 2 * FW_MAG_VAR / (M_N[0] ** 2 + M_N[1] ** 2) * 30.0 / 0.02   # 2σ_ψ²τ/Δt, τ = 30 s
FW_MEKF = dict(accel_bias=True, kin_accel_sigma_mps2=0.05)                     # estimator_task's MEKF


def cruise_turn(T_s=45.0, V=50.0, bank_deg=30.0, t_in=3.0, t_ramp=3.0, turn_deg=120.0, theta_deg=1.0,
                b_g=CRUISE_BG, b_a=CRUISE_BA, hard=CRUISE_HARD, noise=True, seed=3):
    """Level flight at V (pitch θ, no climb), a coordinated turn of ``turn_deg`` at ``bank_deg`` with
    cosine roll-in and roll-out over t_ramp, then straight again. Exact kinematics on a 1 ms grid;
    IMU sample k is the mean over (t_{k−1}, t_k] as the SITL's: gyro Log(R_{k−1}ᵀ R_k)/Δt, specific
    force R_midᵀ((v_k − v_{k−1})/Δt − g_n). Mag m_b = Rᵀ m_n + hard iron; velocity = truth (+ noise)."""
    rng = np.random.default_rng(seed)
    dt = 1e-3
    n = int(round(T_s / dt))
    ts = np.arange(n + 1) * dt
    phi_max = np.radians(bank_deg)
    psid_max = G * np.tan(phi_max) / V
    t_hold = (np.radians(turn_deg) - psid_max * t_ramp) / psid_max    # ramps included: Δψ = turn_deg
    up = np.clip((ts - t_in) / t_ramp, 0, 1)
    down = np.clip((ts - t_in - t_ramp - t_hold) / t_ramp, 0, 1)
    phi = phi_max * 0.5 * (np.cos(np.pi * down) - np.cos(np.pi * up))
    psid = G * np.tan(phi) / V
    psi = np.concatenate([[0.0], np.cumsum(0.5 * (psid[1:] + psid[:-1]) * dt)])
    theta = np.full_like(psi, np.radians(theta_deg))
    r = Rot.from_euler("ZYX", np.column_stack([psi, theta, phi]))
    v = np.column_stack([V * np.cos(psi), V * np.sin(psi), np.zeros_like(psi)])
    r_mid = Rot.from_euler("ZYX", np.column_stack([0.5 * (psi[1:] + psi[:-1]), theta[1:], 0.5 * (phi[1:] + phi[:-1])]))
    f = r_mid.inv().apply((v[1:] - v[:-1]) / dt - [0.0, 0.0, G]) + b_a
    g = (r[:-1].inv() * r[1:]).as_rotvec() / dt + b_g
    m = r[1:].inv().apply(M_N) + hard
    vm = v[1:].copy()
    if noise:                         # the default profile's densities / σ
        g += rng.normal(0, 0.0028 * DEG / np.sqrt(dt), (n, 3))
        f += rng.normal(0, 70e-6 * G / np.sqrt(dt), (n, 3))
        m += rng.normal(0, 0.005, (n, 3))
        vm += rng.normal(0, 0.05, (n, 3))
    return dict(t=np.arange(1, n + 1, dtype=np.int64) * 1000, g=g, f=f, m=m, v=vm, q=wxyz(r[1:]),
                b_g=np.asarray(b_g), b_a=np.asarray(b_a))


def fly_like_firmware(sim, cfg, mag="heading", stamp="sample", latency_ms=120, exact_start=False, on_fix=None,
                      outage_s=None):
    """Align after 50 IMU samples (mean specific force + one mag), mag at 50 Hz (``heading``: the raw
    field as a magnetic heading with the firmware's variance; ``mag``: 3-D), GNSS velocity at 5 Hz
    delivered ``latency_ms`` late with its sample time (or, ``stamp="arrival"``, its arrival time),
    none sampled inside ``outage_s`` = (start, end) seconds."""
    t, g, f, m, v = sim["t"], sim["g"], sim["f"], sim["m"], sim["v"]
    F = Mekf(cfg)
    F.run_batch(t[:50], g[:50], f[:50])
    F.initialise(int(t[49]), f[:50].mean(0), m[49])
    if exact_start:
        F.x[F.layout.x["att"]] = sim["q"][49]
        F.x[F.layout.x["gyro_bias"]] = sim["b_g"]
        if F.layout.has("accel_bias"):
            F.x[F.layout.x["accel_bias"]] = sim["b_a"]
    q = np.full((len(t), 4), np.nan)
    fixes = range(199, len(t), 200)
    k, fi = 50, 0
    while k < len(t):
        e = min(k + 20, len(t))
        F.run_batch(t[k:e], g[k:e], f[k:e], q[k:e])
        i = e - 1
        if mag == "heading":
            F.push("heading", int(t[i]), m[i], FW_HEADING_VAR)
        elif mag == "mag":
            F.push("mag", int(t[i]), m[i], FW_MAG_VAR)
        while fi < len(fixes) and fixes[fi] + latency_ms <= i:
            j = fixes[fi]
            fi += 1
            if outage_s is not None and outage_s[0] * 1e6 <= t[j] < outage_s[1] * 1e6:
                continue
            code = F.set_velocity_ned(v[j], int(t[j] if stamp == "sample" else t[i]), 0.05 ** 2)
            if on_fix is not None:
                on_fix(F, code, j)
        k = e
    return F, q


def roll_pitch_rmse(sim, q, t0_s=5.0):
    """RMSE of roll and pitch (degrees) after t0_s, as `kfsitl run` scores them."""
    s = sim["t"] >= t0_s * 1e6
    e = euler_deg(q[s])[:, :2] - euler_deg(sim["q"][s])[:, :2]
    return np.sqrt(np.mean(((e + 180) % 360 - 180) ** 2, axis=0))


@pytest.fixture(scope="module")
def cruise():
    return cruise_turn()


def test_cruise_turn_kinematics_match_the_sitl_scenario(cruise):
    psi = euler_deg(cruise["q"])[:, 2]
    assert psi[-1] == pytest.approx(120.0, abs=1.0)                       # the 120° heading change
    assert euler_deg(cruise["q"])[:, 0].max() == pytest.approx(30.0, abs=0.1)
    k = np.argmax(euler_deg(cruise["q"])[:, 0])                          # in the turn: ‖f‖ = g / cos φ
    assert np.linalg.norm(cruise["f"][k] - CRUISE_BA) == pytest.approx(G / np.cos(30 * DEG), rel=3e-3)


@pytest.mark.parametrize("accel_bias", [False, True])
def test_velocity_difference_tilt_is_exact_on_noise_free_kinematics(accel_bias):
    """From the true state, every velocity-difference fusion -- delayed 120 ms, through roll-in, the
    turn and roll-out, with a gyro bias -- has a zero innovation (to 1e-5 m/s²): the interval
    integral, its frame (dead-reckoned history, mid-interval rotation), the bias terms and the
    delayed-fusion time alignment are all right. Stamping the fixes at arrival instead gives 0.27
    m/s². With an accelerometer bias the model's one approximation shows: b_a is taken as constant
    in the body frame at the interval's end, while the body turns by up to ~2° in it (4 mm/s²)."""
    sim = cruise_turn(T_s=20.0, noise=False, b_a=CRUISE_BA if accel_bias else np.zeros(3))
    innov = []

    def on_fix(F, code, j):
        if code >= 0:
            innov.append(np.array(F.status[MEAS["gravity"]]["innov"][:3], float))

    F, q = fly_like_firmware(sim, MekfConfig(**FW_MEKF), mag="none", exact_start=True, on_fix=on_fix)
    innov = np.array(innov)
    assert len(innov) >= 95 and F.status[MEAS["gravity"]]["n_rejected"] == 0
    assert np.abs(innov).max() < (1e-2 if accel_bias else 1e-5), np.abs(innov).max()     # m/s²
    assert np.abs(roll_pitch_rmse(sim, q, 0.1)).max() < 0.02


def test_cruise_turn_with_sensor_biases_meets_the_mekf_tilt_target(cruise):
    """The SITL failure (5°/9° roll/pitch RMSE, 4° of pitch in level flight) in miniature: biased gyro
    and accelerometer, hard iron, GNSS velocity 120 ms late. The firmware's MEKF (velocity-difference
    tilt at the fixes' sample times, accelerometer bias estimated, magnetic heading as a weak
    reference) holds roll/pitch to the issue's 0.5° and learns the accelerometer bias."""
    F, q = fly_like_firmware(cruise, MekfConfig(**FW_MEKF))
    rmse = roll_pitch_rmse(cruise, q)
    assert rmse.max() < 0.5, rmse
    s = cruise["t"] >= 5e6
    err = euler_deg(q[s])[:, :2] - euler_deg(cruise["q"][s])[:, :2]
    assert np.abs(err).max() < 1.5, np.abs(err).max()                  # roll-in and roll-out included
    assert np.abs(np.asarray(F.accel_bias_mps2) - CRUISE_BA).max() < 0.05
    assert np.abs(np.degrees(np.asarray(F.gyro_bias_rps) - CRUISE_BG)).max() < 0.05
    assert F.counters()["n_grav_norm_gated"] == 0 and F.counters()["n_meas_late"] == 0
    assert F.status[MEAS["gravity"]]["n_fused"] > 200


def test_cruise_turn_six_state_filter_is_held_to_its_accelerometer_bias_floor(cruise):
    """Without an accelerometer-bias state the tilt error is the bias read as tilt, |b_a|/g per axis
    (roll from body y, pitch from body x): nothing else may add to it (the old ω × v reference added
    degrees). Its floor is what keeps the 6-state filter above the 0.5° target on this profile."""
    _, q = fly_like_firmware(cruise, MekfConfig())
    rmse = roll_pitch_rmse(cruise, q)
    floor = np.degrees(np.abs(CRUISE_BA[[1, 0]]) / G)                 # (roll, pitch): 0.88°, 1.46°
    assert np.all(rmse < floor + 0.3), (rmse, floor)


@pytest.mark.parametrize("variant", ["fix stamped at arrival", "3-D magnetometer"])
def test_cruise_turn_needs_sample_time_velocity_and_heading_only_magnetometer(cruise, variant):
    """Each half of the fix matters: a fix fused as if taken at its arrival (120 ms late) mistimes
    the velocity change against the accelerometer in roll-in and roll-out; a 3-D magnetometer
    update reads the unestimated hard iron as tilt."""
    kw = dict(stamp="arrival") if variant.startswith("fix") else dict(mag="mag")
    _, q = fly_like_firmware(cruise, MekfConfig(**FW_MEKF), **kw)
    _, q_ok = fly_like_firmware(cruise, MekfConfig(**FW_MEKF))
    rmse, rmse_ok = roll_pitch_rmse(cruise, q), roll_pitch_rmse(cruise, q_ok)
    assert rmse.max() > 0.8 and rmse.max() > 2.5 * rmse_ok.max(), (rmse, rmse_ok)


def test_velocity_outage_in_the_turn_falls_back_to_the_last_body_velocity(cruise):
    """GNSS lost for 10 s in the middle of the turn: the tilt updates fall back to the accelerometer
    with ω × v_b from the last fix's body velocity (a steady turn keeps v_b), not to the plain
    model that a coordinated turn drags toward wings-level (in the SITL cruise: 5°/7° RMSE)."""
    F, q = fly_like_firmware(cruise, MekfConfig(**FW_MEKF), outage_s=(8.0, 18.0))
    s = (cruise["t"] >= 8e6) & (cruise["t"] < 18e6)
    err = euler_deg(q[s])[:, :2] - euler_deg(cruise["q"][s])[:, :2]
    assert np.abs(err).max() < 1.5, np.abs(err).max(0)
    assert F.counters()["n_kin_stale"] > 900 and F.counters()["n_grav_norm_gated"] == 0


def test_velocity_fix_intervals_restart_on_jumps_late_and_future_fixes():
    F = _started()
    t0 = F.t_us
    a = np.array([0.0, 0.0, -G])

    def fix(t):
        return F.set_velocity_ned((50.0, 0.0, 0.0), t)

    def imu_to(t):
        while F.t_us < t:
            F.imu(F.t_us + 1000, np.zeros(3), a)

    assert fix(t0 - 50_000) == K.RET_STARTED                 # the ΔV sums start (now, at t0)
    assert fix(t0 - 100_000) == K.RET_REJECTED               # older than the history: stops them
    assert fix(t0 + 5_000) == K.RET_REJECTED                 # not reached yet
    assert F.counters()["n_meas_bad"] == 1 and F.counters()["n_meas_late"] == 1
    assert fix(t0 - 50_000) == K.RET_STARTED
    imu_to(t0 + 100_000)
    assert fix(t0 - 10_000) == K.RET_STARTED                 # sampled before the sums began: waits
    assert fix(t0 + 50_000) == K.RET_STARTED                 # opens an interval
    assert fix(t0 + 100_000) == K.RET_WAIT                   # 50 ms < vel_window_us
    imu_to(t0 + 400_000)
    n = F.status[MEAS["gravity"]]["n_fused"]
    assert fix(t0 + 250_000) == 0                            # fused (FUSE_OK), 200 ms interval
    assert F.status[MEAS["gravity"]]["n_fused"] == n + 1
    assert fix(t0 + 400_000) == 0
    F.imu(F.t_us + 2_000_000, np.zeros(3), a)                # a time jump
    assert fix(F.t_us) == K.RET_STARTED                      # no difference across it
    assert F.counters()["n_grav_norm_gated"] == 0


# ------------------------------------------------------------------------------------------------
# float32
# ------------------------------------------------------------------------------------------------
def test_float32_kernels_take_float32_and_track_float64():
    bias = np.radians([0.3, -0.2, 0.4])
    t, g, f, m, q_true = constant_rate(30.0, np.array([0.2, -0.15, 0.3]), np.radians([10.0, -5.0, 40.0]), bias, 3)
    F64, q64 = _run_with_mag(t, g, f, m, heading=False, dtype=np.float64)
    F32, q32 = _run_with_mag(t, g, f, m, heading=False, dtype=np.float32)
    # the compiled float32 kernel takes float32 buffers (fb); mekf_step shares the same _step
    # (its float32 compile is left to Mekf.warmup to keep this file's cold-cache time down)
    sigs = [s for s in K.mekf_run_batch.nopython_signatures if s.args[0].dtype.name == "float32"]
    assert sigs
    for s in sigs:
        assert s.args[0].dtype.name == "float32" and s.args[1].dtype.name == "int64"   # fb, ib
    assert [s for s in K.mekf_push_meas.nopython_signatures if s.args[4].dtype.name == "float32"]  # mq_z
    assert F32.x.dtype == np.float32 and F32.P.dtype == np.float32
    assert F32.status.dtype["nis"] == np.float32
    late = slice(10_000, None)
    d = nav_tilt_err_deg(q32[late].astype(float), q64[late].astype(float))
    assert np.abs(d).max() < 0.05, np.abs(d).max()
    assert np.abs(np.degrees(np.asarray(F32.gyro_bias_rps, float) - F64.gyro_bias_rps)).max() < 0.01
    assert abs(np.linalg.norm(np.asarray(F32.q_nb, float)) - 1) < 1e-6
    assert np.all(np.linalg.eigvalsh(np.asarray(F32.P, float)) > 0)


# ------------------------------------------------------------------------------------------------
# guards, delays, time jumps
# ------------------------------------------------------------------------------------------------
def _started(dtype=np.float64):
    F = Mekf(MekfConfig(), dtype)
    t = np.arange(1, 200, dtype=np.int64) * 1000
    g = np.zeros((199, 3))
    g[100:, 0] = 0.01
    a = np.tile([0.0, 0.0, -G], (199, 1))
    F.run_batch(t[:100], g[:100], a[:100])
    F.initialise(mag_b=M_N)
    F.run_batch(t[100:], g[100:], a[100:])
    return F


def _one(F, t, g, a):
    """One IMU sample: through Mekf.imu in float64; in float32 through the batch kernel (the same
    compiled _step), so this file compiles the float32 per-call entry point only via warmup()."""
    if F.dtype == np.float64:
        return F.imu(t, g, a)
    F.run_batch(np.array([t]), np.asarray(g)[None], np.asarray(a)[None])
    return None


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("bad", ["nan_gyro", "inf_accel", "huge_gyro", "huge_accel", "dt_zero", "dt_back"])
def test_bad_imu_sample_is_rejected_counted_and_state_untouched(dtype, bad):
    F = _started(dtype)
    fb = F._fb.copy()
    t = F.t_us + 1000
    g, a = np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.0, -G])
    if bad == "nan_gyro":
        g[1] = np.nan
    elif bad == "inf_accel":
        a[2] = -np.inf
    elif bad == "huge_gyro":
        g[0] = 1e3
    elif bad == "huge_accel":
        a[0] = 1e4
    elif bad == "dt_zero":
        t = F.t_us
    else:
        t = F.t_us - 5000
    before = F.counters()
    assert _one(F, t, g, a) in (-1, None)
    after = F.counters()
    key = "n_bad_dt" if bad.startswith("dt") else "n_bad_imu"
    assert after[key] == before[key] + 1
    assert np.array_equal(F._fb, fb)     # x, P, history, work: all untouched


@pytest.mark.parametrize("kind,z", [("mag", [np.nan, 0.0, 0.4]), ("heading", [np.inf]),
                                    ("gravity", [0.0, np.nan, -G])])
def test_nonfinite_measurement_is_rejected_with_status_bit_and_state_untouched(kind, z):
    F = _started()
    x0, P0 = F.x.copy(), F.P.copy()
    F_ref = _started()
    assert F.push(kind, F.t_us, z, 1e-2) == 0
    F.imu(F.t_us + 1000, np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.0, -G]))
    F_ref.imu(F_ref.t_us + 1000, np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.0, -G]))
    st = F.status[MEAS[kind]]
    assert st["flags"] & FUSE_REJECT_NONFINITE and st["n_nonfinite"] == 1 and not st["fused"]
    assert np.array_equal(F.x, F_ref.x) and np.array_equal(F.P, F_ref.P)   # as if never pushed
    assert not np.array_equal(F.x, x0) or not np.array_equal(F.P, P0)


def test_delayed_magnetometer_is_fused_at_its_sample_time():
    """Heading samples delivered 80 ms late, with their sample time: as good as on time; stamped at
    arrival instead, the heading is visibly worse while rotating."""
    t, g, f, m, q_true = constant_rate(20.0, np.array([0.0, 0.0, 0.5]), np.radians([5.0, 3.0, 0.0]),
                                       np.zeros(3), seed=11)
    delay = 80
    noise = np.random.default_rng(4).normal(0, 0.3 * DEG, len(t))

    def run(mode):
        F = Mekf(MekfConfig())
        F.run_batch(t[:200], g[:200], f[:200])
        F.initialise(mag_b=m[199])
        q = np.zeros((len(t), 4))
        pend = []
        for k0 in range(200, len(t), 20):
            e = min(k0 + 20, len(t))
            F.run_batch(t[k0:e], g[k0:e], f[k0:e], q[k0:e])
            pend.append(e - 1)
            while pend and (mode == "on_time" or pend[0] <= e - 1 - delay):
                i = pend.pop(0)
                ts = int(t[i]) if mode != "arrival" else int(t[e - 1])
                F.push("heading", ts, [_true_heading(i) + noise[i]], (0.3 * DEG) ** 2)
        err = nav_tilt_err_deg(q[5000:], q_true[5000:])[:, 2]
        return np.sqrt(np.mean(err ** 2)), F

    def _true_heading(i):       # the heading the sensor saw at its sample time (levelled with truth)
        return Rot.from_quat(np.r_[q_true[i, 1:], q_true[i, 0]]).as_euler("ZYX")[0]

    rms_on, _ = run("on_time")
    rms_late, F_late = run("stamped")
    rms_arr, _ = run("arrival")
    assert F_late.counters()["n_meas_late"] == 0
    assert rms_late < 0.5 and rms_late < 1.5 * rms_on + 0.05, (rms_on, rms_late)
    assert rms_arr > 2 * rms_late, (rms_late, rms_arr)        # 0.5 rad/s × 80 ms = 2.3° if stamped wrong


def test_measurement_older_than_the_history_is_rejected_as_late():
    F = _started()
    assert F.push("mag", F.t_us - 10_000_000, M_N, 1e-4) == -1
    assert F.counters()["n_meas_late"] == 1


def test_time_jump_is_counted_and_survived():
    F = _started()
    P_before = F.P.copy()
    t_jump = F.t_us + 2_000_000
    assert F.imu(t_jump, np.zeros(3), np.array([0.0, 0.0, -G])) == 0
    assert F.counters()["n_bad_dt"] == 1 and F.counters()["n_hist_reset"] == 1
    assert F.t_us == t_jump
    assert np.trace(F.P) > np.trace(P_before)                       # covariance grew for the gap
    assert np.all(np.linalg.eigvalsh(F.P) > 0)
    for k in range(1, 2000):
        assert F.imu(t_jump + k * 1000, np.zeros(3), np.array([0.0, 0.0, -G])) >= 0
    assert np.abs(F.euler_rad[:2]).max() < 0.5 * DEG


def test_initialise_from_sensor_data_alone():
    t, g, f, m, q_true = constant_rate(1.0, np.zeros(3), np.radians([20.0, -10.0, 70.0]), np.zeros(3), seed=2)
    F = Mekf()
    F.run_batch(t, g, f)
    F.push("mag", int(t[-1]), m[-1], 1e-4)
    F.initialise()
    e = euler_deg(np.asarray(F.q_nb)[None, :])[0] - euler_deg(q_true[-1:])[0]
    assert np.abs(e[:2]).max() < 0.5 and abs(e[2]) < 2.0
    assert F.initialised and F.counters()["n_imu"] == 1000


def test_batched_kernel_runs_predict_and_update_every_step():
    t, g, f, m, _ = constant_rate(2.0, np.array([0.1, 0.0, 0.0]), np.zeros(3), np.zeros(3), seed=1)
    F = Mekf(MekfConfig(accel_fuse_every=1))
    F.run_batch(t[:100], g[:100], f[:100])
    F.initialise(mag_b=m[99])
    n = F.run_batch(t[100:], g[100:], f[100:])
    assert n == len(t) - 100 and F.status[MEAS["gravity"]]["n_fused"] == len(t) - 100
