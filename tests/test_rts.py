"""RTS smoothing (estimator/smoothing/rts.py, history.py): FilterPy, covariance order, manifold truth runs."""

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import KalmanFilter, rts_smoother
from scipy.spatial.transform import Rotation

from estimator.eskf.filter import Eskf, EskfConfig
from estimator.eskf.jacobians import discrete_Q
from estimator.smoothing.history import EskfHistory, step_direct
from estimator.smoothing.rts import eskf_minus, eskf_plus, rts_backward, rts_linear


def min_gen_eig(A, B):
    """Smallest eigenvalue over k of B_k^-½ A_k B_k^-½ (the generalised problem A v = λ B v)."""
    return min(scipy.linalg.eigh(a, b, eigvals_only=True).min() for a, b in zip(A, B, strict=True))


def smoothed_not_above_filtered(P_f, P_s, tol=1e-9):
    """All eigenvalues of P_s^-½ P_f P_s^-½ are ≥ 1 − tol."""
    return min_gen_eig(P_f, P_s) >= 1.0 - tol


def random_linear_run(seed, n=4, m=2, N=60):
    rng = np.random.default_rng(seed)
    F = np.eye(n) + 0.1 * rng.normal(size=(n, n))
    A = rng.normal(size=(n, n))
    Q = 0.05 * (A @ A.T) + 0.01 * np.eye(n)
    H = rng.normal(size=(m, n))
    R = np.diag(rng.uniform(0.2, 1.0, m))
    kf = KalmanFilter(dim_x=n, dim_z=m)
    kf.F, kf.Q, kf.H, kf.R = F, Q, H, R
    kf.x, kf.P = np.zeros(n), np.eye(n)
    x = rng.normal(size=n)
    zs = []
    for _ in range(N):
        x = F @ x + rng.multivariate_normal(np.zeros(n), Q)
        zs.append(H @ x + rng.multivariate_normal(np.zeros(m), R))
    mu, cov, _, _ = kf.batch_filter(zs)
    return mu, cov, F, Q


@pytest.mark.parametrize("seed", range(5))
def test_linear_rts_equals_filterpy(seed):
    mu, cov, F, Q = random_linear_run(seed)
    xs_ref, Ps_ref, K_ref, _ = rts_smoother(mu, cov, np.broadcast_to(F, cov.shape), np.broadcast_to(Q, cov.shape))
    xs, Ps, C = rts_linear(mu, cov, F, Q)
    assert np.allclose(xs, xs_ref, atol=1e-10, rtol=0)
    assert np.allclose(Ps, Ps_ref, atol=1e-10, rtol=0)
    assert np.allclose(C, K_ref[:-1], atol=1e-10, rtol=0)
    assert smoothed_not_above_filtered(cov, Ps)
    assert np.array_equal(xs[-1], mu[-1])                      # the last epoch is already smoothed
    # and the order check is not vacuous: a filtered covariance shrunk by 1 % fails it
    assert not smoothed_not_above_filtered(cov * 0.99, Ps)


# ---------------------------------------------------------------- manifold: rotation + position
def quat(rot):
    q = rot.as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


def rot_of(q):
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])


def so3_r3_run(seed, N=400, dt=0.05):
    """A small ESKF on x = [q_nb, p_ned] with gyro-driven attitude, known velocity, vector and position fixes.

    Truth: q_{k+1} = q_k ⊗ Exp(ω_k dt), p_{k+1} = p_k + v_k dt + w_p. Gyro ω_m = ω + n_g; two NED
    reference vectors observed in body frame every step, position every 10th step. Right error
    δθ (q = q̂ ⊗ Exp(δθ)): Φ = blockdiag(Exp(−ω dt) as a matrix, I), Q = blockdiag(σ_g² dt² I, σ_p² I).
    """
    rng = np.random.default_rng(seed)
    sg, sp, sv, spos = 0.02, 0.05, 0.05, 0.5
    v_ref = np.array([[0.0, 0.0, 1.0], [0.6, 0.1, 0.7]])
    q_t = Rotation.from_rotvec([0.1, -0.2, 0.8])
    p_t = np.zeros(3)
    x = np.concatenate([quat(q_t * Rotation.from_rotvec(rng.normal(scale=0.1, size=3))), rng.normal(size=3)])
    P = np.diag([0.1 ** 2] * 3 + [1.0] * 3)
    Q = np.diag([(sg * dt) ** 2] * 3 + [sp ** 2] * 3)
    xs_t, x_f, P_f, x_p, P_p, Phi = [], [], [], [], [], []
    for k in range(N):
        w = np.array([0.3 * np.sin(0.05 * k), 0.2, -0.1 * np.cos(0.03 * k)])
        vel = np.array([2.0, 0.5 * np.sin(0.02 * k), 0.0])
        if k:
            q_t = q_t * Rotation.from_rotvec(w * dt)
            p_t = p_t + vel * dt + rng.normal(scale=sp, size=3)
            wm = w + rng.normal(scale=sg, size=3)
            # prediction
            F = np.eye(6)
            F[:3, :3] = Rotation.from_rotvec(wm * dt).as_matrix().T
            x = np.concatenate([quat(rot_of(x[:4]) * Rotation.from_rotvec(wm * dt)), x[4:] + vel * dt])
            P = F @ P @ F.T + Q
            x_p.append(x.copy())
            P_p.append(P.copy())
            Phi.append(F)
        else:
            x_p.append(x.copy())
            P_p.append(P.copy())
            Phi.append(np.eye(6))
        # vector observations: z = R(q)ᵀ v + n, H = [[Rᵀ v]×, 0]; position every 10th step
        R_hat = rot_of(x[:4]).as_matrix()
        rows, res, var = [], [], []
        for v in v_ref:
            b = R_hat.T @ v
            z = q_t.inv().apply(v) + rng.normal(scale=sv, size=3)
            Hk = np.zeros((3, 6))
            Hk[:, :3] = np.array([[0, -b[2], b[1]], [b[2], 0, -b[0]], [-b[1], b[0], 0]])
            rows.append(Hk)
            res.append(z - b)
            var += [sv ** 2] * 3
        if k % 10 == 0:
            Hk = np.zeros((3, 6))
            Hk[:, 3:] = np.eye(3)
            rows.append(Hk)
            res.append(p_t + rng.normal(scale=spos, size=3) - x[4:])
            var += [spos ** 2] * 3
        H = np.vstack(rows)
        y = np.concatenate(res)
        S = H @ P @ H.T + np.diag(var)
        K = scipy.linalg.solve(S, H @ P, assume_a="pos").T
        IKH = np.eye(6) - K @ H
        P = IKH @ P @ IKH.T + K @ np.diag(var) @ K.T
        dx = K @ y
        x = np.concatenate([quat(rot_of(x[:4]) * Rotation.from_rotvec(dx[:3])), x[4:] + dx[3:]])
        G = np.eye(6)                                    # reset Jacobian G = I − [½δθ]×
        a = 0.5 * dx[:3]
        G[:3, :3] -= np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        P = G @ P @ G.T
        x_f.append(x.copy())
        P_f.append(P.copy())
        xs_t.append(np.concatenate([quat(q_t), p_t]))
    return tuple(np.array(a) for a in (xs_t, x_f, P_f, x_p, P_p, Phi))


def so3_plus(x, d):
    return np.concatenate([quat(rot_of(x[:4]) * Rotation.from_rotvec(d[:3])), x[4:] + d[3:]])


def so3_minus(x, x0):
    return np.concatenate([(rot_of(x0[:4]).inv() * rot_of(x[:4])).as_rotvec(), x[4:] - x0[4:]])


def errors(x_true, x):
    att = np.array([np.linalg.norm(so3_minus(t, e)[:3]) for t, e in zip(x_true, x, strict=True)])
    pos = np.linalg.norm(x_true[:, 4:] - x[:, 4:], axis=1)
    return np.sqrt(np.mean(att ** 2)), np.sqrt(np.mean(pos ** 2))


def test_manifold_rts_beats_the_filter_on_a_known_rotation_position_truth():
    ratios = []
    for seed in range(2):
        x_t, x_f, P_f, x_p, P_p, Phi = so3_r3_run(seed)
        x_s, P_s, _ = rts_backward(x_f, P_f, x_p, P_p, Phi, plus=so3_plus, minus=so3_minus)
        (af, pf), (as_, ps) = errors(x_t, x_f), errors(x_t, x_s)
        ratios.append((as_ / af, ps / pf))
        assert as_ < af and ps < pf, (seed, af, as_, pf, ps)
        assert smoothed_not_above_filtered(P_f, P_s)
        # the smoother's error is consistent with its own covariance (NEES of 6 states within ±25 %)
        e = np.array([so3_minus(t, s) for t, s in zip(x_t, x_s, strict=True)])
        nees = np.mean([ek @ np.linalg.solve(Pk, ek) for ek, Pk in zip(e, P_s, strict=True)])
        assert 6 * 0.75 < nees < 6 * 1.25, nees
    print("\nsmoothed/filtered RMSE (att, pos) per seed:", np.round(ratios, 3).tolist())


def test_eskf_manifold_ops_are_inverse():
    L = Eskf(layout="eskf").layout
    rng = np.random.default_rng(5)
    x = rng.normal(size=L.nx)
    x[L.x["att"]] = quat(Rotation.random(random_state=rng))
    d = rng.normal(scale=0.3, size=L.ndx)
    assert np.allclose(eskf_minus(L, eskf_plus(L, x, d), x), d, atol=1e-12)


# ---------------------------------------------------------------- the real ESKF, recorded at 100 Hz
def eskf_truth_run(seed, T_s=30.0, dt=0.01):
    """Eskf (eskf15 layout) driven by predict_direct/fuse_direct at 100 Hz on a synthetic turning truth."""
    rng = np.random.default_rng(seed)
    cfg = EskfConfig()
    f = Eskf(cfg, layout="eskf15")
    L = f.layout
    g = np.array([0.0, 0.0, cfg.gravity_mps2])
    m_ned = np.array(cfg.mag_ned_gauss)
    q = Rotation.from_euler("ZYX", [0.5, 0.02, -0.01])
    v = np.array([15.0, 0.0, 0.0])
    p = np.zeros(3)
    b_g = rng.normal(scale=cfg.sigma0_gyro_bias_rps / 1.5, size=3)
    b_a = rng.normal(scale=cfg.sigma0_accel_bias_mps2 / 3.0, size=3)
    x0 = np.zeros(L.nx)
    x0[L.x["att"]] = quat(q * Rotation.from_rotvec(rng.normal(scale=[0.02, 0.02, 0.1])))
    x0[L.x["vel"]] = v + rng.normal(scale=0.3, size=3)
    x0[L.x["pos"]] = p + rng.normal(scale=1.0, size=3)
    P0 = np.diag([0.02 ** 2] * 2 + [0.1 ** 2] + [0.3 ** 2] * 3 + [1.0] * 3 + [(cfg.sigma0_gyro_bias_rps) ** 2] * 3
                 + [(cfg.sigma0_accel_bias_mps2) ** 2] * 3)
    f.x[:] = x0
    f.P[:] = P0
    n_ep = int(T_s / dt)
    hist = EskfHistory(L, n_ep + 1)
    hist.log_prior(0, f.x, f.P, np.eye(L.ndx))
    hist.log_posterior(f.x, f.P)
    sg = cfg.gyro_noise / np.sqrt(dt)
    sa = cfg.accel_noise / np.sqrt(dt)
    truth = [np.concatenate([quat(q), v, p])]
    for k in range(1, n_ep + 1):
        t = k * dt
        w = np.array([0.05 * np.sin(0.4 * t), 0.03 * np.cos(0.3 * t), 0.12 * np.sin(0.05 * t)])
        a_n = np.array([0.4 * np.cos(0.1 * t), 0.8 * np.sin(0.07 * t), 0.0])
        f_b = q.inv().apply(a_n - g)                           # specific force at the interval start
        q = q * Rotation.from_rotvec(w * dt)
        p = p + v * dt + 0.5 * a_n * dt * dt
        v = v + a_n * dt
        gyro = w + b_g + rng.normal(scale=sg, size=3)
        accel = f_b + b_a + rng.normal(scale=sa, size=3)
        meas = []
        if k % 20 == 0:                                        # GNSS at 5 Hz
            meas.append(("gnss_pos", p + rng.normal(scale=1.0, size=3), np.ones(3)))
            meas.append(("gnss_vel", v + rng.normal(scale=0.1, size=3), np.full(3, 0.01)))
        if k % 10 == 0:                                        # magnetometer at 10 Hz
            meas.append(("mag", q.inv().apply(m_ned) + rng.normal(scale=cfg.mag_noise_gauss, size=3),
                         np.full(3, cfg.mag_noise_gauss ** 2)))
        step_direct(f, hist, int(round(t * 1e6)), gyro, accel, dt, meas)
        truth.append(np.concatenate([quat(q), v, p]))
    return f, hist, np.array(truth)


def test_eskf_history_transition_reproduces_the_prediction_and_the_smoother_beats_the_filter():
    f, hist, truth = eskf_truth_run(0)
    L = f.layout
    n = hist.n
    # the recorded Φ is the one the kernel applied: P_p[k] = Φ P_f[k−1] Φᵀ + Q_d
    Qd = discrete_Q(L, f.prm, 0.01)
    for k in (1, 500, n - 1):
        P_pred = hist.Phi[k] @ hist.P_f[k - 1] @ hist.Phi[k].T + Qd
        assert np.allclose(hist.P_p[k], P_pred, rtol=1e-9, atol=1e-15)
    x_s, P_s = hist.smooth()
    a, pv = L.x["att"], L.x["pos"]

    def rmse(x):
        att = np.array([np.linalg.norm((rot_of(t[a]).inv() * rot_of(e[a])).as_rotvec())
                        for t, e in zip(truth, x, strict=True)])
        pos = np.sum((truth[:, 7:10] - x[:, pv]) ** 2, axis=1)
        return np.degrees(np.sqrt(np.mean(att[500:] ** 2))), np.sqrt(np.mean(pos[500:]))
    att_f, pos_f = rmse(hist.x_f[:n])
    att_s, pos_s = rmse(x_s)
    print(f"\nESKF 30 s, 5-30 s: attitude RMSE filtered {att_f:.3f} deg, smoothed {att_s:.3f} deg; "
          f"position filtered {pos_f:.3f} m, smoothed {pos_s:.3f} m")
    assert att_s < att_f and pos_s < pos_f
    # Ordering: the ESKF's own update is not monotone here (P_f ≤ P_p fails by up to ~6 %, e.g. the reset
    # P ← G P Gᵀ with G = I − [½δθ]× rotates P), so the linear-RTS bound cannot hold exactly; the smoother
    # must not add to the forward filter's violation.
    forward = min_gen_eig(hist.P_p[1:n], hist.P_f[1:n])
    smoothed = min_gen_eig(hist.P_f[1:n], P_s[1:])
    print(f"min eig: P_p vs P_f {forward:.4f}, P_f vs P_s {smoothed:.4f}")
    assert forward < 1.0 and smoothed >= forward
