"""EnKF and particle filter (issue 19) against the exact KF, with their Monte Carlo error bounded.

Bounds. A sample of N draws from N(x_kf, P) has a mean with standard error √(Pᵢᵢ / N) and a variance
with relative standard error √(2 / N). The EnKF's mean error is that plus the sampling error of its
gain, carried over a few steps by the filter's recursion, so it is a small multiple of √(Pᵢᵢ / N)
(measured ≈ 1.4–1.9 on this system over seeds 0–2). With zᵢₖ = error / SE over every step k and
component i, the tests require RMS(z) ≤ 3 and max |z| ≤ 6 for fixed seeds, and that the error shrinks
like 1/√N (16× the ensemble → ≈ 4× smaller). The particle filter's SE uses the effective sample size.
Each bound is shown to reject a wrong filter (no perturbed observations; a wrong likelihood).
"""

from __future__ import annotations

import numpy as np
from reference_systems import constant_velocity_2d, simulate

from estimator.reference.enkf import enkf_init, enkf_predict, enkf_update, ensemble_moments
from estimator.reference.kf import kf_filter
from estimator.reference.pf import (
    effective_sample_size,
    gaussian_likelihood,
    pf_estimate,
    pf_init,
    pf_predict,
    pf_update,
    pf_weight,
    systematic_resample,
)

SYS = constant_velocity_2d(T=30)
KF_XS, KF_PS, _, _ = kf_filter(SYS.x0, SYS.P0, SYS.zs, SYS.F, SYS.H, SYS.Q, SYS.R)


def _fx(E):
    return E @ SYS.F.T


def _hx(E):
    return E @ SYS.H.T


def run_enkf(N, seed, perturb=True, inflation=1.0):
    """Normalised errors (T, n) of the ensemble mean and of the ensemble variances against the KF."""
    rng = np.random.default_rng(seed)
    E = enkf_init(SYS.x0, SYS.P0, N, rng)
    zm, zv, abs_err = [], [], []
    for k, z in enumerate(SYS.zs):
        E = enkf_predict(E, _fx, SYS.Q, rng, inflation)
        E, _ = enkf_update(E, z, _hx, SYS.R, rng, perturb=perturb)
        m, P = ensemble_moments(E)
        d = np.diag(KF_PS[k])
        zm.append((m - KF_XS[k]) / np.sqrt(d / N))
        zv.append((np.diag(P) / d - 1.0) / np.sqrt(2.0 / N))
        abs_err.append(m - KF_XS[k])
    return np.array(zm), np.array(zv), np.array(abs_err)


def within_mc_bound(z) -> bool:
    return bool(np.sqrt(np.mean(z ** 2)) <= 3.0 and np.max(np.abs(z)) <= 6.0)


def test_enkf_large_ensemble_matches_the_kf_within_its_monte_carlo_error():
    zm, zv, _ = run_enkf(8000, seed=1)
    assert within_mc_bound(zm), (np.sqrt(np.mean(zm ** 2)), np.abs(zm).max())
    assert within_mc_bound(zv), (np.sqrt(np.mean(zv ** 2)), np.abs(zv).max())


def test_enkf_error_shrinks_like_one_over_root_n():
    _, _, small = run_enkf(500, seed=2)
    _, _, large = run_enkf(8000, seed=2)
    ratio = np.sqrt(np.mean(small ** 2)) / np.sqrt(np.mean(large ** 2))
    assert 2.0 < ratio < 8.0, ratio                 # √16 = 4


def test_enkf_without_perturbed_observations_fails_the_bound():
    zm, zv, _ = run_enkf(8000, seed=1, perturb=False)
    assert not within_mc_bound(zv) and np.mean(zv) < -6.0      # spread too small by K R Kᵀ


def test_enkf_inflation_widens_the_spread_and_the_run_is_deterministic():
    _, zv1, e1 = run_enkf(2000, seed=4, inflation=1.0)
    _, zv2, _ = run_enkf(2000, seed=4, inflation=1.05)
    assert np.mean(zv2) > np.mean(zv1) + 3.0
    _, _, e1b = run_enkf(2000, seed=4, inflation=1.0)
    assert np.array_equal(e1, e1b)


# --- particle filter on a 1-D AR(1) ------------------------------------------------------------------
A1, H1, Q1, R1 = np.array([[0.95]]), np.array([[1.0]]), np.array([[0.1]]), np.array([[0.5]])
S1 = simulate(A1, H1, Q1, R1, np.array([0.0]), np.array([[1.0]]), 40, seed=3)
KF1_XS, KF1_PS, _, _ = kf_filter(S1.x0, S1.P0, S1.zs, A1, H1, Q1, R1)


def run_pf(N, seed, R_model=R1):
    rng = np.random.default_rng(seed)
    X, w = pf_init(S1.x0, S1.P0, N, rng)
    lik = gaussian_likelihood(lambda X: X @ H1.T, R_model)
    zm, zv, n_resampled = [], [], 0
    for k, z in enumerate(S1.zs):
        X = pf_predict(X, lambda X: X @ A1.T, Q1, rng)
        ess = effective_sample_size(pf_weight(w, z, X, lik))
        X, w, resampled = pf_update(X, w, z, lik, rng)
        n_resampled += resampled
        m, P = pf_estimate(X, w)
        zm.append((m[0] - KF1_XS[k, 0]) / np.sqrt(KF1_PS[k, 0, 0] / ess))
        zv.append((P[0, 0] / KF1_PS[k, 0, 0] - 1.0) / np.sqrt(2.0 / ess))
    return np.array(zm), np.array(zv), n_resampled, X


def test_pf_with_many_particles_matches_the_kf_on_a_1d_problem():
    zm, zv, n_resampled, _ = run_pf(20000, seed=0)
    assert n_resampled > 0                          # the ESS < N/2 path was exercised
    assert within_mc_bound(zm), (np.sqrt(np.mean(zm ** 2)), np.abs(zm).max())
    assert within_mc_bound(zv), (np.sqrt(np.mean(zv ** 2)), np.abs(zv).max())


def test_pf_with_a_wrong_likelihood_fails_the_bound():
    zm, _, _, _ = run_pf(20000, seed=0, R_model=1.5 * R1)
    assert not within_mc_bound(zm)


def test_pf_is_deterministic_from_its_seed():
    assert np.array_equal(run_pf(2000, seed=5)[3], run_pf(2000, seed=5)[3])


def test_systematic_resampling_keeps_floor_or_ceil_of_n_w_copies():
    rng = np.random.default_rng(9)
    w = rng.random(1000) ** 4
    w /= w.sum()
    idx = systematic_resample(w, rng)
    counts = np.bincount(idx, minlength=len(w))
    assert counts.sum() == len(w)
    assert np.all(counts >= np.floor(len(w) * w) - 1e-9) and np.all(counts <= np.ceil(len(w) * w) + 1e-9)


def test_ess_resampling_threshold_is_half_n():
    rng = np.random.default_rng(0)
    X = np.linspace(-1, 1, 100)[:, None]
    w = np.full(100, 0.01)

    def flat(z, X):
        return np.ones(len(X))

    def peaked(z, X):
        return np.exp(-0.5 * (X[:, 0] / 0.05) ** 2)
    assert not pf_update(X, w, np.zeros(1), flat, rng)[2]
    Xr, wr, resampled = pf_update(X, w, np.zeros(1), peaked, rng)
    assert resampled and np.allclose(wr, 0.01) and np.abs(Xr).max() < 0.5


def test_filterpy_enkf_sits_inside_the_same_bound():
    """An independent EnKF (FilterPy's, seeded through numpy's global state) passes the same bound:
    the bound measures the method's Monte Carlo error, not a quirk of ours."""
    from filterpy.kalman import EnsembleKalmanFilter

    N = 1000
    np.random.seed(12)
    f = EnsembleKalmanFilter(SYS.x0.copy(), SYS.P0.copy(), 2, 0.1, N,
                             lambda x: SYS.H @ x, lambda x, dt: SYS.F @ x)
    f.Q, f.R = SYS.Q, SYS.R
    zm = []
    for k, z in enumerate(SYS.zs):
        f.predict()
        f.update(z)
        zm.append((f.x - KF_XS[k]) / np.sqrt(np.diag(KF_PS[k]) / N))
    assert within_mc_bound(np.array(zm))
