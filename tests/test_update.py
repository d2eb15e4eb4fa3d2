"""The shared update against FilterPy's Joseph-form KalmanFilter, plus its guards."""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from estimator.core.status import FUSE_OK, FUSE_REJECT_GATE, FUSE_REJECT_NONFINITE, new_status
from estimator.core.update import cholesky_inplace, cholesky_solve, kalman_update


def work(n):
    """dx, S, G, HP, Kt, Bt, u"""
    return (np.zeros(n), np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, n)), np.zeros((6, n)),
            np.zeros((6, n)), np.zeros(6))


def random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


@pytest.mark.parametrize("seed", range(10))
def test_update_equals_filterpy_joseph(seed):
    rng = np.random.default_rng(seed)
    n, m = 9, int(rng.integers(1, 7))
    P = random_spd(rng, n)
    P_prior = P.copy()
    cols = np.sort(rng.choice(n, size=int(rng.integers(m, n + 1)), replace=False))
    Hc = np.zeros((6, 12))
    Hc[:m, :len(cols)] = rng.normal(size=(m, len(cols)))
    H = np.zeros((m, n))
    H[:, cols] = Hc[:m, :len(cols)]
    r = rng.uniform(0.5, 2.0, m)
    z = rng.normal(size=m)
    hcols = np.zeros(12, np.int64)
    hcols[:len(cols)] = cols
    y = np.zeros(6)
    y[:m] = z                                    # prior mean 0 → innovation = z
    rr = np.zeros(6)
    rr[:m] = r
    dx, S, G, HP, Kt, Bt, u = work(n)
    st = new_status()
    code = kalman_update(P, y, Hc, hcols, len(cols), rr, m, 1e6, np.zeros(n), np.full(n, 1e9),
                         dx, S, G, HP, Kt, Bt, u, st, 0, 123)
    assert code == FUSE_OK
    kf = KalmanFilter(dim_x=n, dim_z=m)
    kf.x = np.zeros(n)
    kf.P = P_prior.copy()
    kf.H, kf.R = H, np.diag(r)
    kf.update(z)                                   # FilterPy's update is the Joseph form
    assert np.allclose(dx, kf.x, atol=1e-10)
    assert np.allclose(P, kf.P, atol=1e-10)
    assert np.allclose(P, P.T, atol=0)
    assert st[0]["fused"] and st[0]["t_fused_us"] == 123
    nis = z @ np.linalg.solve(H @ P_prior @ H.T + np.diag(r), z)
    assert st[0]["nis"] == pytest.approx(nis, rel=1e-10)


def test_cholesky_solve_matches_numpy():
    rng = np.random.default_rng(3)
    for m in range(1, 7):
        S = random_spd(rng, m)
        L = np.zeros((6, 6))
        L[:m, :m] = S
        assert cholesky_inplace(L, m)
        b = np.zeros(6)
        b[:m] = rng.normal(size=m)
        ref = np.linalg.solve(S, b[:m])
        cholesky_solve(L, m, b)
        assert np.allclose(b[:m], ref, atol=1e-12)
    bad = -np.eye(6)
    assert not cholesky_inplace(bad, 3)


@pytest.mark.parametrize("poison", ["y", "r", "H"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_nonfinite_measurement_is_rejected_and_state_untouched(poison, value):
    rng = np.random.default_rng(5)
    n, m = 6, 3
    P = random_spd(rng, n)
    P0 = P.copy()
    Hc = np.zeros((6, 12))
    Hc[:m, :m] = np.eye(m)
    hcols = np.arange(12, dtype=np.int64)
    y, r = np.zeros(6), np.ones(6)
    y[:m] = 0.1
    {"y": y, "r": r, "H": Hc[0]}[poison][1] = value
    dx, S, G, HP, Kt, Bt, u = work(n)
    st = new_status()
    code = kalman_update(P, y, Hc, hcols, m, r, m, 5.0, np.zeros(n), np.full(n, 1e9), dx, S, G, HP, Kt, Bt, u, st, 2, 0)
    assert code == FUSE_REJECT_NONFINITE
    assert np.array_equal(P, P0)
    assert st[2]["n_nonfinite"] == 1 and st[2]["rejected"] and not st[2]["fused"]


def test_gate_rejects_outlier_and_counts_it():
    n, m = 3, 1
    P = np.eye(n)
    P0 = P.copy()
    Hc = np.zeros((6, 12))
    Hc[0, 0] = 1.0
    hcols = np.arange(12, dtype=np.int64)
    y, r = np.zeros(6), np.ones(6)
    y[0] = 10.0                    # S = 2 → NIS = 50; 5-σ gate → ratio 2
    dx, S, G, HP, Kt, Bt, u = work(n)
    st = new_status()
    code = kalman_update(P, y, Hc, hcols, 1, r, m, 5.0, np.zeros(n), np.full(n, 1e9), dx, S, G, HP, Kt, Bt, u, st, 1, 0)
    assert code == FUSE_REJECT_GATE and st[1]["test_ratio"] == pytest.approx(2.0)
    assert np.array_equal(P, P0) and st[1]["n_rejected"] == 1


def test_variance_floor_engages():
    n = 2
    P = np.eye(n) * 1e-3
    Hc = np.zeros((6, 12))
    Hc[0, 0] = 1.0
    hcols = np.arange(12, dtype=np.int64)
    y, r = np.zeros(6), np.full(6, 1e-12)
    dx, S, G, HP, Kt, Bt, u = work(n)
    st = new_status()
    floor = np.array([1e-6, 1e-6])
    assert kalman_update(P, y, Hc, hcols, 1, r, 1, 5.0, floor, np.full(n, 1e9), dx, S, G, HP, Kt, Bt, u, st, 0, 0) == 0
    assert P[0, 0] == pytest.approx(1e-6)       # would be ≈1e-12 without the floor
