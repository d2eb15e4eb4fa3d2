"""``--filter ukf`` and ``--filter ckf``: the scaled UT and the cubature rule on the manifold (issue 19).

* the CKF is the UKF with α = 1, β = 0, κ = 0, to rounding (and the default UKF, β = 2, is not);
* the manifold filter's points, ŷ and S are estimator/reference/sigma_points.py's, for several (α, β, κ);
* a negative central weight Wc₀ keeps P positive definite (the central form) where the plain form
  loses it;
* each filter on ``cruise`` 40 s: roll, pitch RMSE ≤ 1.0°, yaw ≤ 3.0°, ANEES reported against χ²;
* ``ukfm`` is the documented alias of ``ukf``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimator.eskf.filter import EskfConfig
from estimator.reference.sigma_points import cubature_points, merwe_points, sigma_points, unscented_transform
from estimator.smoothing.consistency import chi2_bounds
from estimator.ukfm import kernels as K
from estimator.ukfm.ukf import Ukfm

MAG = np.array([0.21, 0.01, 0.42])          # the measurement sequences' field (gauss, NED)


def _quat(rot):
    q = rot.as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


def _start(u: Ukfm, att_sigma_rad=(0.2, 0.2, 0.6), seed=3):
    """A start with a large attitude uncertainty, so the transforms are far from linear."""
    L = u.layout
    rng = np.random.default_rng(seed)
    x0 = np.zeros(L.nx)
    x0[L.x["att"]] = _quat(Rotation.from_euler("ZYX", [0.4, 0.05, -0.03]))
    x0[L.x["vel"]] = [12.0, 1.0, -0.5]
    x0[L.x["pos"]] = [3.0, -2.0, -50.0]
    x0[L.x["accel_bias"]] = rng.normal(scale=0.02, size=3)
    sig = np.full(L.ndx, 0.05)
    sig[L.dx["att"]] = att_sigma_rad
    sig[L.dx["vel"]], sig[L.dx["pos"]] = 1.0, 3.0
    sig[L.dx["gyro_bias"]] = 1e-3
    A = rng.normal(size=(L.ndx, L.ndx)) * 0.1 + np.eye(L.ndx)      # correlated, so every column of L matters
    C = A @ A.T
    d = np.sqrt(np.diag(C))
    P0 = (C / np.outer(d, d)) * np.outer(sig, sig)
    u.start(x0, P0)


def _sequence(u: Ukfm, steps=60, seed=4):
    """Predicts and fusions of every kind; returns the (x, P) after each step."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        g = np.array([0.3 * np.sin(0.1 * k), 0.2, -0.4]) + rng.normal(scale=0.01, size=3)
        a = np.array([0.5, -0.3, -9.7]) + rng.normal(scale=0.05, size=3)
        assert u.predict(g, a, 0.01)
        out.append((u.x.copy(), u.P.copy()))
        if k % 5 == 0:
            assert u.fuse("mag", MAG + rng.normal(scale=0.01, size=3), np.full(3, 1e-4))
        if k % 10 == 0:
            assert u.fuse("gnss_pos", [3.0, -2.0, -50.0] + rng.normal(size=3), np.full(3, 1.0))
            assert u.fuse("gnss_vel", [12.0, 1.0, -0.5] + rng.normal(scale=0.1, size=3), np.full(3, 0.01))
            assert u.fuse("baro", [50.0 + rng.normal()], [1.0])
        out.append((u.x.copy(), u.P.copy()))
    return out


@pytest.mark.parametrize("layout", ["eskf15", "eskf"])
def test_ckf_equals_the_ukf_with_alpha_1_beta_0_kappa_0(layout):
    runs = {}
    for key, kw in (("ckf", {"points": "cubature"}),
                    ("ukf100", {"points": "ut", "alpha": 1.0, "beta": 0.0, "kappa": 0.0}),
                    ("ukf", {"points": "ut"})):                         # the default β = 2
        u = Ukfm(EskfConfig(), layout=layout, **kw)
        _start(u)
        runs[key] = _sequence(u)
    def worst(other, i, rel):
        return max(np.max(np.abs(a[i] - b[i])) / (np.max(np.abs(a[i])) if rel else 1.0)
                   for a, b in zip(runs["ckf"], runs[other], strict=True))

    dx, dP, dP2 = worst("ukf100", 0, False), worst("ukf100", 1, True), worst("ukf", 1, True)
    print(f"\n{layout}: CKF vs UKF(1,0,0): max |Δx| {dx:.2e}, max |ΔP|/|P| {dP:.2e}; "
          f"vs UKF(1,2,0): {dP2:.2e}")
    assert dx < 1e-12 and dP < 1e-12
    assert dP2 > 1e-9                   # the comparison can tell two point sets apart: β = 2 is another filter


def _update_once(ps_kw, kind="mag", z=MAG, var=(1e-4,) * 3, form="auto", att_sigma=(0.2, 0.2, 0.6)):
    u = Ukfm(EskfConfig(), layout="eskf15", form=form, **ps_kw)
    _start(u, att_sigma)
    x_pre, P_pre = u.x.copy(), u.P.copy()
    ok = u.fuse(kind, np.asarray(z, float), np.asarray(var, float))
    return u, x_pre, P_pre, ok


@pytest.mark.parametrize("kw", [{"points": "cubature"}, {"points": "ut"},
                                {"points": "ut", "alpha": 0.5, "beta": 2.0, "kappa": 0.0},
                                {"points": "ut", "alpha": 1.0, "beta": 0.0, "kappa": -12.0},   # Wc₀ < 0
                                {"points": "ut", "alpha": 0.8, "beta": 2.0, "kappa": 1.0}])
def test_manifold_points_weights_and_transform_equal_the_reference(kw):
    n = 15
    ps = cubature_points(n) if kw["points"] == "cubature" else merwe_points(n, kw.get("alpha", 1.0),
                                                                             kw.get("beta", 2.0),
                                                                             kw.get("kappa", 0.0))
    u, x_pre, P_pre, ok = _update_once(kw)
    assert ok
    sp = u.sp
    # the weights: Wᵢ = 1 / (2(n + λ)), the spread √(n + λ), the centre's Wm₀, Wc₀
    assert 0.5 / sp[K.SP_NL] == pytest.approx(ps.Wm[-1], rel=1e-15)
    assert np.sqrt(sp[K.SP_NL]) == pytest.approx(ps.c, rel=1e-15)
    if ps.central:
        assert (sp[K.SP_WM0], sp[K.SP_WC0]) == (ps.Wm[0], ps.Wc[0])
        assert sum([sp[K.SP_WM0]] + [0.5 / sp[K.SP_NL]] * 2 * n) == pytest.approx(1.0, abs=1e-9)
    # the tangent-space points: the reference's rows about 0 (kernel rows 2j, 2j+1 = +, − column j)
    X_ref = sigma_points(ps, np.zeros(n), P_pre)
    off = 1 if ps.central else 0
    np.testing.assert_allclose(u.Xi[0::2], X_ref[off:off + n], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(u.Xi[1::2], X_ref[off + n:], rtol=1e-12, atol=1e-14)
    # ŷ and S: the reference transform of the kernel's own transformed points
    Y = np.concatenate(([u.y0[None, :]] if ps.central else []) + [u.Ys[0::2], u.Ys[1::2]])
    ybar, S_ref = unscented_transform(ps, Y, np.diag([1e-4] * 3))
    np.testing.assert_allclose(u.yhat, ybar, rtol=1e-13, atol=1e-15)
    Lc = np.tril(u.S)
    np.testing.assert_allclose(Lc @ Lc.T, S_ref, rtol=1e-10, atol=1e-15)


def _pd(P) -> bool:
    return bool(np.all(np.linalg.eigvalsh(0.5 * (P + P.T)) > 0.0))


NEG = {"points": "ut", "alpha": 1.0, "beta": 0.0, "kappa": -13.0}   # n = 15: λ = −13, Wm₀ = Wc₀ = −6.5


def test_negative_central_weight_keeps_P_positive_definite_where_the_plain_form_loses_it():
    ps = merwe_points(15, 1.0, 0.0, -13.0)
    assert ps.Wc[0] < 0.0
    # a magnetometer fix with a near-exact R under a 1 rad attitude uncertainty: far from linear
    R = np.diag([1e-8] * 3)
    plain, _, P_pre, ok_plain = _update_once(NEG, form="plain", att_sigma=(1.0, 1.0, 1.5), var=np.diag(R))
    auto, _, _, ok_auto = _update_once(NEG, form="auto", att_sigma=(1.0, 1.0, 1.5), var=np.diag(R))
    assert _pd(P_pre)
    # the same transformed points through the reference: the standard form's S is indefinite, the central PD
    Y = np.concatenate([auto.y0[None, :], auto.Ys[0::2], auto.Ys[1::2]])
    S_std = unscented_transform(ps, Y, R, central_form=False)[1]
    S_cen = unscented_transform(ps, Y, R, central_form=True)[1]
    print(f"\nS eigenvalues: standard {np.linalg.eigvalsh(S_std)}, central {np.linalg.eigvalsh(S_cen)}")
    assert not _pd(S_std) and _pd(S_cen)
    # the plain form (S about ŷ with Wc₀ < 0) is refused (S not positive definite); the central form fuses
    assert not ok_plain
    assert ok_auto and _pd(auto.P) and np.all(np.isfinite(auto.x))
    # and over a sequence of predictions and fusions the central form stays positive definite
    u = Ukfm(EskfConfig(), layout="eskf15", **NEG)
    _start(u, (1.0, 1.0, 1.5))
    for _x, P in _sequence(u, steps=40):
        assert _pd(P)


def test_plain_prediction_loses_positive_definiteness_with_beta_below_alpha_squared():
    """The prediction's ξ̄ ξ̄ᵀ term with β − α² < 0 (the plain form) against the central form's drop."""
    kw = {"points": "ut", "alpha": 1.0, "beta": -3.0, "kappa": -10.0}    # n = 15: Wm₀ = −2, Wc₀ = −5, β − α² = −4
    assert merwe_points(15, **{k: kw[k] for k in ("alpha", "beta", "kappa")}).Wc[0] < 0.0
    res = {}
    for form in ("plain", "auto"):
        u = Ukfm(EskfConfig(), layout="eskf15", form=form, **kw)
        _start(u, (1.2, 1.2, 1.5))
        ok = u.predict(np.array([3.0, -2.0, 4.0]), np.array([5.0, 3.0, -9.0]), 0.3)
        res[form] = (ok, u.P.copy())
    assert res["auto"][0] and _pd(res["auto"][1])
    assert not _pd(res["plain"][1])


def test_the_default_alpha_keeps_float32_where_a_small_alpha_loses_it():
    """α = 1 (Wm₀ = 0) against UKF-M's α = 10⁻³ (Wm₀ ≈ −10⁶): one GNSS position fusion, float32 vs float64."""
    err = {}
    for alpha in (1.0, 1e-3):
        r = {}
        for dt in (np.float64, np.float32):
            u = Ukfm(EskfConfig(), layout="eskf15", dtype=dt, points="ut", alpha=alpha)
            _start(u)
            assert u.fuse("gnss_pos", np.array([3.5, -2.0, -49.0]), np.full(3, 1.0))
            r[dt] = (u.yhat.astype(float), u.x.astype(float))
        err[alpha] = [np.abs(r[np.float32][i] - r[np.float64][i]).max() for i in (0, 1)]
    print(f"\nfloat32 − float64 after one fusion, max |Δŷ|, |Δx|: α = 1 {err[1.0]}, α = 1e-3 {err[1e-3]}")
    assert err[1.0][0] < 1e-4 and err[1.0][1] < 1e-4
    assert err[1e-3][0] > 0.1 and err[1e-3][1] > 0.1        # metres: the cancellation of Wm₀ y₀ + Σ Wᵢ yᵢ


# ------------------------------------------------------------------------------------------- cruise
def _cruise(filt):
    from hil.run import RunConfig, run
    from hil.scenario import load_scenario

    sc = load_scenario("cruise")
    t0 = time.process_time()
    r = run(RunConfig(scenario=sc, filter=filt, seed=2, duration_s=40, mavlink_out=None, quiet=True))
    return r, time.process_time() - t0


@pytest.fixture(scope="module")
def ukf_run():
    return _cruise("ukf")


@pytest.fixture(scope="module")
def ckf_run():
    return _cruise("ckf")


def _check_cruise(name, r, cpu_s):
    from tools.report import metrics, nees_summary

    m = metrics(r, 5.0)
    n = nees_summary(r, 5.0)
    att = m["attitude_rmse_deg"]
    lines = []
    for s, v in n.items():
        lo, hi = chi2_bounds(v["dof"], v["epochs"])
        lines.append(f"{s} {v['mean']:.2f} (dof {v['dof']}, χ² 95 % [{lo:.2f}, {hi:.2f}])")
    print(f"\n{name} cruise 40 s ({cpu_s:.1f} s CPU): RMSE roll {att['roll']:.3f}° pitch {att['pitch']:.3f}° "
          f"yaw {att['yaw']:.3f}°, horizontal {m['position_rmse_m']['horizontal']:.2f} m; ANEES " + "; ".join(lines))
    assert att["roll"] <= 1.0 and att["pitch"] <= 1.0 and att["yaw"] <= 3.0, att
    for v in n.values():
        assert v["epochs"] > 300 and np.isfinite(v["mean"])
    st = r.fusion
    assert st["gnss_pos"]["fused"] >= 195 and st["mag"]["fused"] >= 1900


def test_ukf_on_cruise(ukf_run):
    _check_cruise("ukf", *ukf_run)


def test_ckf_on_cruise(ckf_run):
    _check_cruise("ckf", *ckf_run)


def test_ukfm_is_the_documented_alias_of_ukf():
    from firmware_sim.estimator_task import FILTER_ALIASES, FILTERS, make_filter

    assert FILTER_ALIASES["ukfm"] == "ukf" and "alias of ukf" in FILTERS["ukfm"]
    a, b, c = (make_filter(f, np.float64, EskfConfig()) for f in ("ukfm", "ukf", "ckf"))
    assert a.u.points.central and np.array_equal(a.u.sp, b.u.sp)
    assert not c.u.points.central and not np.array_equal(a.u.sp, c.u.sp)
    assert (a.name, b.name, c.name) == ("ukfm", "ukf", "ckf")
