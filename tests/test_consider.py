"""Schmidt consider update (estimator/smoothing/consider.py): Joseph form, ordering, Monte Carlo consistency.

System (GNSS-like, 1-D): x = [p (m), v (m/s)] with a constant-velocity model, and a consider
parameter c (m), a constant position offset of the receiver (a lever arm along the axis, say):
z = p + c + n. Three filters see the same data: one estimates c, one considers it, one ignores it.
"""

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from estimator.smoothing.consider import consider_update
from estimator.smoothing.consistency import chi2_bounds

DT = 0.2
F3 = np.array([[1.0, DT, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
Q3 = np.diag([0.0, 0.0, 0.0])
Q3[:2, :2] = 0.2 ** 2 * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
H3 = np.array([[1.0, 0.0, 1.0]])
R1 = np.array([[0.5 ** 2]])
SIGMA_C = 1.0
P0 = np.diag([4.0, 1.0, SIGMA_C ** 2])


def test_consider_update_never_moves_the_parameter_and_keeps_its_variance():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    H = rng.normal(size=(2, 5))
    R = np.diag([0.3, 0.7])
    y = rng.normal(size=2)
    dx, Pp = consider_update(P, y, H, R, [3, 4])
    assert np.all(dx[3:] == 0.0) and np.allclose(Pp[3:, 3:], P[3:, 3:], atol=1e-12)
    # with nothing considered it is the plain Kalman (Joseph) update of FilterPy
    dx0, P0u = consider_update(P, y, H, R, [])
    kf = KalmanFilter(dim_x=5, dim_z=2)
    kf.x, kf.P, kf.H, kf.R = np.zeros(5), P.copy(), H, R
    kf.update(y)
    assert np.allclose(dx0, kf.x, atol=1e-12) and np.allclose(P0u, kf.P, atol=1e-12)
    # Joseph with K_s equals the explicit formula
    K = np.linalg.solve(H @ P @ H.T + R, H @ P).T
    K[3:] = 0.0
    IKH = np.eye(5) - K @ H
    assert np.allclose(Pp, IKH @ P @ IKH.T + K @ R @ K.T, atol=1e-12)
    assert np.allclose(dx, K @ y, atol=1e-12)


def test_short_form_with_zeroed_rows_is_wrong_by_monte_carlo():
    """One consider update from a known prior; the true error covariance by 200 000 samples."""
    rng = np.random.default_rng(1)
    P = np.array([[2.0, 0.3, 0.4], [0.3, 1.0, -0.2], [0.4, -0.2, 1.5]])
    H = np.array([[1.0, 0.5, 1.0]])
    R = np.array([[0.25]])
    _, P_joseph = consider_update(P, np.zeros(1), H, R, [2])
    K = np.linalg.solve(H @ P @ H.T + R, H @ P).T
    K[2] = 0.0
    P_short = (np.eye(3) - K @ H) @ P
    N = 200_000
    x = rng.multivariate_normal(np.zeros(3), P, size=N)        # truth around a zero prior mean
    z = x @ H.T + rng.normal(scale=0.5, size=(N, 1))
    e = x - z @ K.T                                             # error after x̂ = K_s z
    P_mc = e.T @ e / N
    se = np.sqrt((np.outer(np.diag(P_mc), np.diag(P_mc)) + P_mc ** 2) / N)   # MC standard error
    assert np.all(np.abs(P_mc - P_joseph) < 5 * se)
    assert not np.allclose(P_short, P_short.T, atol=1e-3)       # not even symmetric
    bad = np.abs(P_mc - P_short) > 5 * se
    assert bad.any() and not bad[:2, :2].any()                  # the cross-covariance with c is wrong
    # symmetrising does not repair it
    P_sym = 0.5 * (P_short + P_short.T)
    assert (np.abs(P_mc - P_sym) > 5 * se).any()


def run_three_filters(runs=200, T=60, seed=2):
    """Estimate c / consider c / ignore c, with the true c off by its stated σ in every run."""
    rng = np.random.default_rng(seed)
    Lq = np.linalg.cholesky(Q3[:2, :2])
    nees = {"estimate": np.zeros((runs, T)), "consider": np.zeros((runs, T)), "ignore": np.zeros((runs, T))}
    P_last = {}
    for r in range(runs):
        x = np.concatenate([rng.normal(scale=np.sqrt(np.diag(P0)[:2])), [SIGMA_C]])   # c = +1 σ
        xe, Pe = np.zeros(3), P0.copy()
        xc, Pc = np.zeros(3), P0.copy()
        xi, Pi = np.zeros(2), P0[:2, :2].copy()
        w = rng.normal(size=(T, 2)) @ Lq.T
        v = rng.normal(scale=np.sqrt(R1[0, 0]), size=T)
        for k in range(T):
            x = F3 @ x
            x[:2] += w[k]
            z = H3 @ x + v[k]
            xe, Pe = F3 @ xe, F3 @ Pe @ F3.T + Q3
            xc, Pc = F3 @ xc, F3 @ Pc @ F3.T + Q3
            xi, Pi = F3[:2, :2] @ xi, F3[:2, :2] @ Pi @ F3[:2, :2].T + Q3[:2, :2]
            dx, Pe = consider_update(Pe, z - H3 @ xe, H3, R1, [])
            xe = xe + dx
            dx, Pc = consider_update(Pc, z - H3 @ xc, H3, R1, [2])
            xc = xc + dx
            dx, Pi = consider_update(Pi, z - H3[:, :2] @ xi, H3[:, :2], R1, [])
            xi = xi + dx
            for name, xh, Ph in (("estimate", xe[:2], Pe[:2, :2]), ("consider", xc[:2], Pc[:2, :2]),
                                 ("ignore", xi, Pi)):
                e = x[:2] - xh
                nees[name][r, k] = e @ np.linalg.solve(Ph, e)
        assert xc[2] == 0.0                                      # never updated
    P_last.update(estimate=Pe, consider=Pc, ignore=Pi)
    return nees, P_last


@pytest.fixture(scope="module")
def three():
    return run_three_filters()


def test_consider_covariance_is_above_the_estimating_filter(three):
    _, P = three
    lam = np.linalg.eigvalsh(np.linalg.solve(np.linalg.cholesky(P["estimate"]),
                                             np.linalg.solve(np.linalg.cholesky(P["estimate"]), P["consider"]).T))
    assert lam.min() >= 1.0 - 1e-9                               # P_consider ≥ P_estimate (whole matrix)
    assert P["consider"][0, 0] > 1.1 * P["estimate"][0, 0]     # and visibly so for position (1.06 vs 0.86)
    assert P["ignore"][0, 0] < P["estimate"][0, 0]             # the ignoring filter claims even less


def test_consider_stays_consistent_and_ignoring_is_over_confident(three):
    nees, _ = three
    runs = nees["consider"].shape[0]
    lo, hi = chi2_bounds(2, runs)
    m_consider = nees["consider"][:, 10:].mean(axis=0)           # per-epoch ANEES after the first 2 s
    m_ignore = nees["ignore"][:, 10:].mean(axis=0)
    m_estimate = nees["estimate"][:, 10:].mean(axis=0)
    print(f"\nANEES (2 dof, {runs} runs, bounds [{lo:.2f}, {hi:.2f}]): estimate {m_estimate.mean():.2f}, "
          f"consider {m_consider.mean():.2f}, ignore {m_ignore.mean():.2f}")
    assert lo < m_consider.mean() < hi and np.mean((m_consider > lo) & (m_consider < hi)) > 0.8
    assert lo < m_estimate.mean() < hi
    assert m_ignore.mean() > 2 * hi and np.mean(m_ignore > hi) > 0.9


def test_float32_kernel_matches_float64():
    """The same compiled source runs in float32 (no promotion: outputs stay float32) and agrees to ~1e-6."""
    from estimator.smoothing.consider import schmidt_update
    rng = np.random.default_rng(5)
    A = rng.normal(size=(5, 5))
    P = A @ A.T + np.eye(5)
    H = rng.normal(size=(2, 5))
    y = rng.normal(size=2)
    mask = np.array([False, False, False, True, True])
    out = {}
    for dt in (np.float64, np.float32):
        Pd, dx = P.astype(dt), np.zeros(5, dt)
        assert schmidt_update(Pd, y.astype(dt), H.astype(dt), np.diag([0.3, 0.7]).astype(dt), mask, dx,
                              np.zeros((2, 5), dt), np.zeros((2, 5), dt), np.zeros((2, 2), dt), np.zeros(2, dt))
        out[dt] = (dx, Pd)
    assert out[np.float32][1].dtype == np.float32
    assert np.allclose(out[np.float32][0], out[np.float64][0], rtol=1e-5, atol=1e-5)
    assert np.allclose(out[np.float32][1], out[np.float64][1], rtol=1e-5, atol=1e-5)
