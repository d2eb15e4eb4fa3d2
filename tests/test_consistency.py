"""NEES / NIS / ANEES (estimator/smoothing/consistency.py) against scipy.stats and a FilterPy linear KF."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

from estimator.core.layout import eskf_layout
from estimator.smoothing.consistency import (
    anees,
    anees_report,
    chi2_bounds,
    error_state,
    nees_epochs,
    nees_report,
    nees_subsets,
    nis_report,
    subset_indices,
)


@pytest.mark.parametrize("dof,lo,hi", [(9, 7.55, 10.58), (15, 13.10, 17.02), (22, 19.69, 24.44)])
def test_anees_bounds_for_30_runs(dof, lo, hi):
    a, b = chi2_bounds(dof, 30)
    assert (round(a, 2), round(b, 2)) == (lo, hi)
    rep = anees(np.full((30, 4), float(dof)), dof)
    assert (round(rep["lower"], 2), round(rep["upper"], 2)) == (lo, hi)
    assert rep["runs"] == 30 and rep["dof"] == dof and rep["epochs_inside"] == 1.0


def test_subsets_come_from_the_layout():
    L = eskf_layout("eskf")
    for name, blocks in (("9dof", ("att", "vel", "pos")),
                         ("core15", ("att", "vel", "pos", "gyro_bias", "accel_bias"))):
        want = np.concatenate([np.arange(L.dx[b].start, L.dx[b].stop) for b in blocks])
        assert np.array_equal(subset_indices(L, name), want)
    assert np.array_equal(subset_indices(L, "full"), np.arange(L.ndx)) and L.ndx == 22
    assert len(subset_indices(eskf_layout("eskf15"), "full")) == 15
    with pytest.raises(ValueError, match="unknown NEES subset"):
        subset_indices(L, "att_only")


def random_nominal(L, rng, T):
    x = rng.normal(size=(T, L.nx))
    q = Rotation.random(T, random_state=rng).as_quat()            # scipy [x, y, z, w]
    x[:, L.x["att"]] = np.column_stack([q[:, 3], q[:, :3]])
    return x


def test_attitude_error_is_right_body_frame():
    """q_true = q̂ ⊗ Exp(δθ) (CONVENTIONS.md) is recovered; the left (NED) error is not."""
    L = eskf_layout("eskf")
    rng = np.random.default_rng(1)
    T = 50
    x_est = random_nominal(L, rng, T)
    e_true = rng.normal(scale=0.3, size=(T, L.ndx))
    x_true = x_est.copy()
    qe = x_est[:, L.x["att"]]
    r_est = Rotation.from_quat(np.column_stack([qe[:, 1:], qe[:, 0]]))
    r_true = r_est * Rotation.from_rotvec(e_true[:, L.dx["att"]])     # scipy a * b = Hamilton a ⊗ b
    qt = r_true.as_quat()
    x_true[:, L.x["att"]] = np.column_stack([qt[:, 3], qt[:, :3]])
    for b in L.blocks:
        if b.ndx and b.name != "att":
            x_true[:, L.x[b.name]] = x_est[:, L.x[b.name]] + e_true[:, L.dx[b.name]]
    e = error_state(L, x_est, x_true)
    assert np.allclose(e, e_true, atol=1e-12, rtol=0)
    r_left = Rotation.from_rotvec(e_true[:, L.dx["att"]]) * r_est
    ql = r_left.as_quat()
    x_left = x_true.copy()
    x_left[:, L.x["att"]] = np.column_stack([ql[:, 3], ql[:, :3]])
    assert np.max(np.abs(error_state(L, x_est, x_left)[:, L.dx["att"]] - e_true[:, L.dx["att"]])) > 0.05


def test_nees_mean_is_the_dimension_when_p_is_the_error_covariance():
    L = eskf_layout("eskf")
    rng = np.random.default_rng(2)
    T = 2000
    A = rng.normal(size=(L.ndx, L.ndx))
    P = A @ A.T / L.ndx + 0.1 * np.eye(L.ndx)
    e = rng.multivariate_normal(np.zeros(L.ndx), P, size=T)
    Ps = np.broadcast_to(P, (T, L.ndx, L.ndx))
    rep = nees_report(L, e, Ps)
    for s, d in (("9dof", 9), ("core15", 15), ("full", 22)):
        lo, hi = chi2_bounds(d, T)
        assert rep[s]["dof"] == d and lo < rep[s]["mean"] < hi
    rep2 = nees_report(L, e, Ps * 0.5)                      # over-confident by 2: NEES doubles
    assert rep2["full"]["mean"] == pytest.approx(2 * rep["full"]["mean"], rel=1e-9)
    # per-epoch values equal a direct solve
    k = 17
    assert nees_epochs(e[k:k + 1], P[None])[0] == pytest.approx(e[k] @ np.linalg.solve(P, e[k]), rel=1e-10)


# ---------------------------------------------------------------- linear KF, known system
DT = 0.1
F = np.array([[1, DT, 0, 0], [0, 1, 0, 0], [0, 0, 1, DT], [0, 0, 0, 1.0]])
H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
Q_TRUE = np.kron(np.eye(2), 0.5 ** 2 * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]]))
R_TRUE = np.eye(2) * 0.3 ** 2


def linear_runs(q_scale, runs=30, T=100, seed=0):
    """Per-run, per-epoch NEES (runs, T) and the NIS of every update, for a filter with Q = q_scale·Q_true."""
    rng = np.random.default_rng(seed)
    P0 = np.diag([1.0, 0.5, 1.0, 0.5])
    Lq, Lr = np.linalg.cholesky(Q_TRUE), np.linalg.cholesky(R_TRUE)
    out = np.zeros((runs, T))
    nis = []
    for r in range(runs):
        x = np.sqrt(np.diag(P0)) * rng.normal(size=4)
        w = rng.normal(size=(T, 4)) @ Lq.T
        v = rng.normal(size=(T, 2)) @ Lr.T
        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.x, kf.P, kf.F, kf.H = np.zeros(4), P0.copy(), F, H
        kf.Q, kf.R = Q_TRUE * q_scale, R_TRUE
        for k in range(T):
            x = F @ x + w[k]
            kf.predict()
            kf.update(H @ x + v[k])
            nis.append(float(kf.y @ np.linalg.solve(kf.S, kf.y)))
            e = x - kf.x
            out[r, k] = e @ np.linalg.solve(kf.P, e)
    return out, np.array(nis)


def test_anees_of_a_consistent_linear_kf_is_inside_and_a_wrong_q_is_outside():
    good, nis_good = linear_runs(1.0)
    bad, nis_bad = linear_runs(0.01)
    a_good, a_bad = anees(good, 4), anees(bad, 4)
    assert a_good["lower"] < a_good["value"] < a_good["upper"]
    assert a_good["epochs_inside"] >= 0.85
    assert a_bad["value"] > a_bad["upper"] and a_bad["epochs_inside"] < 0.2
    n_good = nis_report({"gnss_pos": (nis_good, 2)})["gnss_pos"]
    n_bad = nis_report({"gnss_pos": (nis_bad, 2)})["gnss_pos"]
    assert set(n_good) == {"mean", "lower", "upper", "dof", "count"} and n_good["count"] == 30 * 100
    assert n_good["lower"] < n_good["mean"] < n_good["upper"]
    assert n_bad["mean"] > n_bad["upper"]


def test_report_shapes_and_bad_keys():
    L = eskf_layout("eskf")
    rng = np.random.default_rng(4)
    T = 20
    e = rng.normal(size=(T, L.ndx))
    P = np.broadcast_to(np.eye(L.ndx), (T, L.ndx, L.ndx))
    rep = nees_report(L, e, P)
    assert set(rep) == {"9dof", "core15", "full"} and set(rep["9dof"]) == {"mean", "dof"}
    runs = [nees_subsets(L, rng.normal(size=(T, L.ndx)), P) for _ in range(3)]
    ar = anees_report(L, runs)
    assert set(ar) == {"9dof", "core15", "full"}
    assert set(ar["full"]) == {"value", "lower", "upper", "dof", "runs", "epochs_inside"} and ar["full"]["runs"] == 3
    with pytest.raises(ValueError, match="unknown NIS sensor"):
        nis_report({"lidar": ([1.0], 1)})
