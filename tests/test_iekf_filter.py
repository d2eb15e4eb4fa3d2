"""The iterated ESKF in the ESKF's own fusion path (estimator/eskf/iterated_update.py, ``--filter iekf``).

* with one step (``iekf_max_iter = 1``) the iterated kernel is the plain ESKF fusion, bit for bit,
  also through the delayed horizon; linear models (baro, GNSS without lever arm) are not iterated;
* on strongly nonlinear single measurements (magnetometer with a large yaw error, GNSS position with
  an attitude-coupled lever arm) the in-kernel result is the single-step MAP found independently by
  ``scipy.optimize.least_squares`` (Gauss-Newton, LM and Armijo alike), its covariance the inverse
  Hessian there, and it differs from the single-step ESKF;
* the step count reaches the status record;
* ``kfsitl run --filter iekf`` flies the default scenario as well as the ESKF does, also in float32.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from estimator.core.status import MEAS
from estimator.eskf.filter import Eskf, EskfConfig, fuse_direct, run_batch

G = np.array([0.0, 0.0, -9.80665])
LEVER = (0.8, -0.5, -0.3)


def _filter(dtype=np.float64, seed=0, **kw) -> Eskf:
    """An initialised 22-state ESKF with a correlated prior covariance (fixed by ``seed``)."""
    f = Eskf(EskfConfig(**kw), "eskf", dtype)
    f.initialise(10_000, G, np.array(f.cfg.mag_ned_gauss), np.zeros(3), np.zeros(3))
    rng = np.random.default_rng(seed)
    n = f.layout.ndx
    sd = np.sqrt(np.diag(f.P).astype(float))
    sd[f.layout.dx["att"]] = np.radians([8.0, 8.0, 35.0])
    C = rng.normal(size=(n, n)) * 0.15
    Cor = np.eye(n) + C @ C.T
    d = 1 / np.sqrt(np.diag(Cor))
    Cor = Cor * d[:, None] * d[None, :]
    f.P[:] = (sd[:, None] * Cor * sd[None, :]).astype(dtype)
    return f


def _mag_z(f: Eskf, euler_deg=(6.0, -5.0, 55.0)):
    """A magnetometer sample from a true attitude far from the filter's (identity) one."""
    R = Rotation.from_euler("ZYX", np.radians(euler_deg[::-1])).as_matrix()
    return R.T @ np.array(f.cfg.mag_ned_gauss, float) + np.array([0.01, -0.02, 0.015]), np.full(3, 0.004 ** 2)


def _gnss_z(f: Eskf, euler_deg=(5.0, 4.0, 60.0)):
    R = Rotation.from_euler("ZYX", np.radians(euler_deg[::-1])).as_matrix()
    return R @ np.array(LEVER) + np.array([0.3, -0.2, 0.1]), np.full(3, 0.02 ** 2)


MEAS_CASES = {"mag": (_mag_z, {}), "gnss_pos": (_gnss_z, {"lever_arm_b_m": LEVER})}


def _h(kind, f: Eskf, q_wxyz, xv):
    """Independent numpy model of h(x) (scipy rotations)."""
    L = f.layout
    R = Rotation.from_quat(np.r_[q_wxyz[1:], q_wxyz[0]]).as_matrix()
    if kind == "mag":
        return R.T @ np.array(f.cfg.mag_ned_gauss, float) + xv[L.x["mag_bias"]]
    return xv[L.x["pos"]] + R @ np.array(LEVER) + xv[L.x["gnss_bias"]]


def _map(kind, f: Eskf, z, var):
    """The single-step MAP over the chart ξ at x̄ (x = x̄ ⊞ ξ) with scipy least_squares."""
    L = f.layout
    xb = f.x.astype(float).copy()
    P = f.P.astype(float)
    Lc = np.linalg.cholesky(P)
    rb = Rotation.from_quat(np.r_[xb[1:4], xb[0]])

    def state(xi):
        xv = xb.copy()
        for b in L.blocks:
            if b.ndx and b.name != "att":
                xv[L.x[b.name]] += xi[L.dx[b.name]]
        q = (rb * Rotation.from_rotvec(xi[L.dx["att"]])).as_quat()
        return np.r_[q[3], q[:3]], xv

    def res(xi):
        q, xv = state(xi)
        return np.r_[np.linalg.solve(Lc, xi), (z - _h(kind, f, q, xv)) / np.sqrt(var)]

    sol = least_squares(res, np.zeros(L.ndx), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm", jac="3-point")
    return sol, state


def _tangent_diff(f: Eskf, x_a, x_b):
    """x_a ⊟ x_b over every error block (attitude: body-frame rotation vector)."""
    L = f.layout
    out = np.zeros(L.ndx)
    ra = Rotation.from_quat(np.r_[x_a[1:4], x_a[0]])
    rb = Rotation.from_quat(np.r_[x_b[1:4], x_b[0]])
    out[L.dx["att"]] = (rb.inv() * ra).as_rotvec()
    for b in L.blocks:
        if b.ndx and b.name != "att":
            out[L.dx[b.name]] = x_a[L.x[b.name]] - x_b[L.x[b.name]]
    return out


# ------------------------------------------------------------------------------- (a) one step = ESKF
@pytest.mark.parametrize("kind", ["mag", "gnss_pos", "gnss_vel"])
def test_one_step_is_the_plain_eskf_bit_for_bit(kind):
    extra = {} if kind == "mag" else {"lever_arm_b_m": LEVER}
    plain = _filter(**extra)
    one = _filter(iterated=True, iekf_max_iter=1, **extra)
    four = _filter(iterated=True, iekf_max_iter=4, iekf_tol=0.0, iekf_mode="gn", **extra)
    z, var = _mag_z(plain) if kind == "mag" else _gnss_z(plain)
    for f in (plain, one, four):
        assert fuse_direct(f, kind, 20_000, z, var) == 0
    assert np.array_equal(one.x, plain.x) and np.array_equal(one.P, plain.P)
    assert one.status.tobytes() == plain.status.tobytes()
    assert plain.status[MEAS[kind]]["n_iter"] == 1
    # more steps move the result (the flag is live), from the same gate and prior record
    assert np.abs(_tangent_diff(four, four.x, plain.x)).max() > 1e-6
    rp, r4 = plain.status[MEAS[kind]], four.status[MEAS[kind]]
    assert r4["n_iter"] == 4 and r4["nis"] == rp["nis"] and np.array_equal(r4["innov"], rp["innov"])


def test_linear_models_are_not_iterated():
    plain, it = _filter(), _filter(iterated=True, iekf_max_iter=6, iekf_tol=0.0)
    for f in (plain, it):
        assert fuse_direct(f, "baro", 20_000, [0.7], [0.01]) == 0
        assert fuse_direct(f, "gnss_pos", 20_000, [0.5, -0.4, 0.3], [0.04] * 3) == 0    # zero lever arm
        assert fuse_direct(f, "gnss_vel", 20_000, [0.2, 0.1, -0.1], [0.01] * 3) == 0
    assert np.array_equal(it.x, plain.x) and np.array_equal(it.P, plain.P)
    assert it.status.tobytes() == plain.status.tobytes()


def _replay(f: Eskf, n_imu=600):
    """Delayed-horizon replay: IMU in a gentle turn, magnetometer and lever-arm GNSS measurements."""
    t = 20_000 + 1000 * np.arange(n_imu, dtype=np.int64)
    imu = np.tile(np.r_[0.0, 0.0, 0.15, 0.1, 0.0, -9.80665], (n_imu, 1))
    meas = []
    for k in range(0, n_imu, 20):
        z, var = _mag_z(f, (3.0, -2.0, 30.0 + 0.1 * k))
        meas.append((k, "mag", int(t[k]) - 5000, z, var))
        if k % 200 == 0:
            zg, vg = _gnss_z(f)
            meas.append((k, "gnss_pos", int(t[k]) - 5000, zg, vg))
    return run_batch(f, t, imu, meas)


def test_one_step_equals_eskf_through_the_delayed_horizon():
    plain = _filter(lever_arm_b_m=LEVER)
    one = _filter(iterated=True, iekf_max_iter=1, lever_arm_b_m=LEVER)
    assert _replay(plain) == _replay(one) > 10
    assert np.array_equal(one.x, plain.x) and np.array_equal(one.xo, plain.xo) and np.array_equal(one.P, plain.P)
    assert one.status.tobytes() == plain.status.tobytes()


# ------------------------------------------------------------------------------- (b) the MAP
@pytest.mark.parametrize("mode", ["gn", "lm", "armijo"])
@pytest.mark.parametrize("kind", ["mag", "gnss_pos"])
def test_iterated_fusion_is_the_single_step_map(kind, mode):
    zfun, extra = MEAS_CASES[kind]
    f = _filter(iterated=True, iekf_max_iter=60, iekf_tol=1e-13, iekf_mode=mode, **extra)
    plain = _filter(**extra)
    z, var = zfun(f)
    xb = f.x.copy()
    sol, state = _map(kind, f, z, var)
    assert sol.success
    q, xv = state(sol.x)
    x_map = xv.copy()
    x_map[0:4] = q
    assert fuse_direct(f, kind, 20_000, z, var) == 0
    assert fuse_direct(plain, kind, 20_000, z, var) == 0
    err = np.abs(_tangent_diff(f, f.x, x_map))
    assert err.max() < 1e-8, err.max()
    # the single step stops well short of the MAP (strongly nonlinear case)
    assert np.abs(_tangent_diff(f, plain.x, x_map)).max() > 1e-3
    rec = f.status[MEAS[kind]]
    assert 3 <= rec["n_iter"] < 60
    # the chart coordinate of the result is the MAP's, and the covariance is the inverse Hessian
    # of the MAP cost there, carried to the iterate's tangent space: A⁻¹ (JᵀJ)⁻¹ A⁻ᵀ
    assert np.allclose(_tangent_diff(f, f.x, xb), sol.x, atol=1e-8)
    Jls = sol.jac
    cov_xi = np.linalg.inv(Jls.T @ Jls)
    phi = sol.x[f.layout.dx["att"]]
    Ainv = np.eye(f.layout.ndx)
    Ainv[0:3, 0:3] = _jr(phi)
    cov = Ainv @ cov_xi @ Ainv.T
    assert np.allclose(f.P, cov, rtol=1e-4, atol=1e-12 + 1e-4 * np.abs(cov).max())


def _jr(phi):
    th = np.linalg.norm(phi)
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    return np.eye(3) - (1 - np.cos(th)) / th ** 2 * K + (th - np.sin(th)) / th ** 3 * K @ K


# ------------------------------------------------------------------------------- (c) status
def test_step_count_reaches_the_status_record():
    f = _filter(iterated=True, iekf_max_iter=4, iekf_tol=0.0, iekf_mode="gn")
    z, var = _mag_z(f)
    fuse_direct(f, "mag", 20_000, z, var)
    rec = f.status[MEAS["mag"]]
    assert rec["n_iter"] == 4 and rec["iter_sum"] == 4 and rec["n_fused"] == 1
    fuse_direct(f, "mag", 30_000, z, var)          # near the MAP now: converges at a loose tolerance
    assert f.status[MEAS["mag"]]["iter_sum"] == 8
    g = _filter(iterated=True, iekf_max_iter=8, iekf_tol=1e-5)
    fuse_direct(g, "mag", 20_000, z, var)
    n1 = int(g.status[MEAS["mag"]]["n_iter"])
    fuse_direct(g, "mag", 30_000, z, var)
    n2 = int(g.status[MEAS["mag"]]["n_iter"])
    assert 2 <= n2 < n1 <= 8 and g.status[MEAS["mag"]]["iter_sum"] == n1 + n2
    # through the delayed horizon, every fused measurement adds its steps
    h = _filter(iterated=True, iekf_max_iter=4, iekf_tol=1e-9, lever_arm_b_m=LEVER)
    _replay(h)
    for kind in ("mag", "gnss_pos"):
        r = h.status[MEAS[kind]]
        assert r["n_fused"] > 0 and r["n_fused"] < r["iter_sum"] <= 4 * r["n_fused"]


def test_gate_is_on_the_prior_and_rejects_untouched():
    plain = _filter(gates_sigma={"gnss_pos": 5.0, "gnss_vel": 5.0, "baro": 5.0, "mag": 1.0})
    it = _filter(iterated=True, gates_sigma={"gnss_pos": 5.0, "gnss_vel": 5.0, "baro": 5.0, "mag": 1.0})
    z, var = _mag_z(plain, (0.0, 0.0, 170.0))
    x0, P0 = it.x.copy(), it.P.copy()
    assert fuse_direct(plain, "mag", 20_000, z, var) == fuse_direct(it, "mag", 20_000, z, var) == 2
    assert np.array_equal(it.x, x0) and np.array_equal(it.P, P0)
    assert it.status.tobytes() == plain.status.tobytes()


# ------------------------------------------------------------------------------- (e) float32
def test_float32_iterated_fusion_matches_float64():
    out = {}
    for dt in (np.float64, np.float32):
        f = _filter(dt, iterated=True, iekf_max_iter=6, iekf_tol=1e-6)
        z, var = _mag_z(f)
        assert fuse_direct(f, "mag", 20_000, z, var) == 0
        assert f.x.dtype == dt and np.all(np.isfinite(f.x)) and np.all(np.isfinite(f.P))
        out[dt] = f
    d = _tangent_diff(out[np.float64], out[np.float32].x.astype(float), out[np.float64].x)
    assert np.abs(d).max() < 1e-4
    assert np.allclose(out[np.float32].P, out[np.float64].P, rtol=2e-3, atol=1e-9)


# ------------------------------------------------------------------------------- (d) end to end
def test_iekf_flies_the_default_scenario_like_the_eskf():
    """Seeds 1-3, 25 s: median RMSE within 1.5x of the ESKF's (per seed the two differ both ways:
    with plain Gauss-Newton, seed 3 has a yaw transient after alignment; the default Armijo step
    control avoids it)."""
    from hil.run import RunConfig, run
    from hil.scenario import load_scenario
    from tools.report import metrics

    sc = load_scenario("cruise")
    rows = {"eskf": [], "iekf": []}
    for seed in (1, 2, 3):
        for filt in rows:
            res = run(RunConfig(scenario=sc, filter=filt, seed=seed, duration_s=25.0, out_dir=None,
                                mavlink_out=None, quiet=True))
            m = metrics(res, 5.0)
            # consistency of the published estimate against its own 1-σ (attitude, position)
            sel = res.valid & (res.t_us >= 5_000_000)
            de = (res.estimate["euler_deg"][sel] - res.truth["euler_deg"][sel] + 180.0) % 360.0 - 180.0
            dp = res.estimate["p"][sel] - res.truth["p"][sel]
            z2 = np.c_[de / res.estimate["sigma_euler_deg"][sel], dp / res.estimate["sigma_p"][sel]] ** 2
            m["nees_diag"] = float(z2.sum(axis=1).mean())
            m["fusion"] = res.fusion
            rows[filt].append(m)

    def med(filt, get):
        return float(np.median([get(m) for m in rows[filt]]))
    for ax in ("roll", "pitch", "yaw"):
        e = med("eskf", lambda m, ax=ax: m["attitude_rmse_deg"][ax])
        i = med("iekf", lambda m, ax=ax: m["attitude_rmse_deg"][ax])
        assert i <= 1.5 * e, (ax, i, e)
    assert med("iekf", lambda m: m["position_rmse_m"]["horizontal"]) <= 1.5 * med(
        "eskf", lambda m: m["position_rmse_m"]["horizontal"])
    for m in rows["iekf"]:
        assert np.isfinite(m["nees_diag"]) and 0.5 < m["nees_diag"] < 30.0, m["nees_diag"]
        assert m["fusion"]["mag"]["fused"] > 500 and m["fusion"]["gnss_pos"]["fused"] > 50
    assert med("iekf", lambda m: m["nees_diag"]) < 2.0 * med("eskf", lambda m: m["nees_diag"])


def test_cli_run_filter_iekf_float32(tmp_path):
    from tools.cli import main

    out = tmp_path / "o"
    assert main(["run", "--filter", "iekf", "--dtype", "float32", "--duration", "12", "--out", str(out),
                 "--mavlink-out", "none", "--zenoh", "none", "--quiet"]) == 0
    rep = json.loads((out / "report.json").read_text())
    att = rep["attitude_rmse_deg"]
    assert all(np.isfinite(att[k]) and att[k] < 3.0 for k in ("roll", "pitch", "yaw"))
    assert np.isfinite(rep["position_rmse_m"]["horizontal"]) and rep["position_rmse_m"]["horizontal"] < 10.0
