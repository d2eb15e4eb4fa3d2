"""UKF-M (estimator/ukfm/ukf.py) against the ESKF on a nearly linear, low-noise problem with known truth."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.eskf.filter import Eskf, EskfConfig, fuse_direct, predict_direct
from estimator.smoothing.consistency import error_state, nees_report
from estimator.ukfm.ukf import Ukfm


def quat(rot):
    q = rot.as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


def side_by_side(seed=0, T_s=20.0, dt=0.01, layout="eskf15"):
    """ESKF (predict_direct/fuse_direct) and UKF-M on the same IMU, GNSS, magnetometer (and baro) data.

    With the 22-state layout the GNSS Gauss-Markov τ is made very long: the ESKF holds that bias's
    mean between fixes while UKF-M decays it (ukfm/kernels.py), a model difference, not a UKF one.
    """
    rng = np.random.default_rng(seed)
    cfg = EskfConfig(gnss_bias_tau_s=1e6)
    f = Eskf(cfg, layout=layout)
    u = Ukfm(cfg, layout=layout)
    L = f.layout
    g = np.array([0.0, 0.0, cfg.gravity_mps2])
    m_ned = np.array(cfg.mag_ned_gauss)
    q = Rotation.from_euler("ZYX", [0.5, 0.02, -0.01])
    v = np.array([15.0, 0.0, 0.0])
    p = np.zeros(3)
    b_g = rng.normal(scale=1e-4, size=3)
    b_a = rng.normal(scale=0.01, size=3)
    x0 = np.zeros(L.nx)
    x0[L.x["att"]] = quat(q * Rotation.from_rotvec(rng.normal(scale=[0.005, 0.005, 0.01])))
    x0[L.x["vel"]] = v + rng.normal(scale=0.05, size=3)
    x0[L.x["pos"]] = p + rng.normal(scale=0.2, size=3)
    sig = np.zeros(L.ndx)
    sig[L.dx["att"]] = [0.005, 0.005, 0.01]
    sig[L.dx["vel"]], sig[L.dx["pos"]], sig[L.dx["gyro_bias"]], sig[L.dx["accel_bias"]] = 0.05, 0.2, 2e-4, 0.02
    for name, s0 in (("mag_bias", 0.005), ("baro_bias", 0.2), ("gnss_bias", 0.1)):
        if L.has(name):
            sig[L.dx[name]] = s0
    P0 = np.diag(sig ** 2)
    f.x[:] = x0
    f.P[:] = P0
    u.start(x0, P0)
    sg, sa = cfg.gyro_noise / np.sqrt(dt), cfg.accel_noise / np.sqrt(dt)
    xe, xu, Pe, Pu, xt = [], [], [], [], []
    for k in range(1, int(T_s / dt) + 1):
        t = k * dt
        w = np.array([0.05 * np.sin(0.4 * t), 0.03 * np.cos(0.3 * t), 0.12 * np.sin(0.05 * t)])
        a_n = np.array([0.4 * np.cos(0.1 * t), 0.8 * np.sin(0.07 * t), 0.0])
        f_b = q.inv().apply(a_n - g)
        q = q * Rotation.from_rotvec(w * dt)
        p = p + v * dt + 0.5 * a_n * dt * dt
        v = v + a_n * dt
        gyro = w + b_g + rng.normal(scale=sg, size=3)
        accel = f_b + b_a + rng.normal(scale=sa, size=3)
        predict_direct(f, gyro, accel, dt)
        assert u.predict(gyro, accel, dt)
        meas = []
        if k % 20 == 0:
            meas.append(("gnss_pos", p + rng.normal(scale=0.1, size=3), np.full(3, 0.01)))
            meas.append(("gnss_vel", v + rng.normal(scale=0.02, size=3), np.full(3, 4e-4)))
        if k % 10 == 0:
            meas.append(("mag", q.inv().apply(m_ned) + rng.normal(scale=0.002, size=3), np.full(3, 0.002 ** 2)))
            if L.has("baro_bias"):
                meas.append(("baro", np.array([-p[2] + rng.normal(scale=0.05)]), np.array([0.05 ** 2])))
        for kind, z, var in meas:
            fuse_direct(f, kind, int(round(t * 1e6)), z, var)
            assert u.fuse(kind, z, var)
        xt_k = x0.copy()
        xt_k[L.x["att"]], xt_k[L.x["vel"]], xt_k[L.x["pos"]] = quat(q), v, p
        xt_k[L.x["gyro_bias"]], xt_k[L.x["accel_bias"]] = b_g, b_a
        xe.append(np.array(f.x, copy=True))
        xu.append(u.x.copy())
        Pe.append(np.array(f.P, copy=True))
        Pu.append(u.P.copy())
        xt.append(xt_k)
    return L, np.array(xe), np.array(xu), np.array(Pe), np.array(Pu), np.array(xt)


@pytest.fixture(scope="module")
def run():
    return side_by_side()


@pytest.mark.parametrize("layout", ["eskf15", "eskf"])
def test_ukfm_agrees_with_the_eskf_on_a_nearly_linear_problem(run, layout):
    L, xe, xu, Pe, Pu, xt = run if layout == "eskf15" else side_by_side(T_s=10.0, layout=layout)
    d = error_state(L, xe, xu)                        # UKF-M ⊟ ESKF, per epoch
    sig = np.sqrt(np.diagonal(Pe, axis1=1, axis2=2))
    # the two estimates differ by a small fraction of the ESKF's own σ, in every state, at every epoch
    ratio = np.abs(d) / sig
    print(f"\n{layout}: max |UKF-M ⊟ ESKF| / σ_ESKF: {ratio.max():.3f} (att {ratio[:, L.dx['att']].max():.3f}, "
          f"pos {ratio[:, L.dx['pos']].max():.3f})")
    assert ratio.max() < 0.05                          # measured 0.010
    # and carry the same covariance (variances within 3 %; measured 0.991…1.003)
    vr = np.diagonal(Pu, axis1=1, axis2=2) / np.diagonal(Pe, axis1=1, axis2=2)
    print(f"variance ratio UKF-M/ESKF {vr.min():.4f}…{vr.max():.4f}")
    assert 0.97 < vr.min() and vr.max() < 1.03, (vr.min(), vr.max())


def test_ukfm_consistency_reported_beside_the_eskf(run):
    L, xe, xu, Pe, Pu, xt = run
    mask = np.arange(xe.shape[0]) >= 500                       # after 5 s
    ne = nees_report(L, error_state(L, xe, xt), Pe, mask, subsets=("9dof", "core15"))
    nu = nees_report(L, error_state(L, xu, xt), Pu, mask, subsets=("9dof", "core15"))
    print(f"\nNEES (one run, 5-20 s): ESKF {ne['9dof']['mean']:.2f}/{ne['core15']['mean']:.2f}, "
          f"UKF-M {nu['9dof']['mean']:.2f}/{nu['core15']['mean']:.2f} (9dof/core15)")
    for s in ("9dof", "core15"):
        assert nu[s]["mean"] == pytest.approx(ne[s]["mean"], rel=0.2)


def test_ukfm_rejects_unknown_kinds():
    with pytest.raises(ValueError, match="no model for 'lidar'"):
        Ukfm().fuse("lidar", np.zeros(3), np.ones(3))
