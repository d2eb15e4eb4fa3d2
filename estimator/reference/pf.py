"""Bootstrap particle filter: systematic resampling when ESS < N/2, then roughening (Gordon et al. 1993).

Particles ``X`` (N, n), normalised weights ``w`` (N,). ``fx`` maps all particles at once,
(N, n) → (N, n); the likelihood ``lik(z, X) -> (N,)`` weighs all of them at once.
All randomness comes from the ``Generator`` passed in.

    predict:    Xᵢ ← f(Xᵢ) + wᵢ,  wᵢ ~ N(0, Q)
    update:     wᵢ ← wᵢ p(z | Xᵢ) / Σⱼ wⱼ p(z | Xⱼ)
    ESS = 1 / Σ wᵢ²;  if ESS < N/2: systematic resampling (one uniform u ~ U[0, 1/N), the points
                u + j/N against the weights' cumulative sum), weights reset to 1/N, then
    roughening: Xᵢ += σ εᵢ, εᵢ ~ N(0, I), σ_d = K · (max − min of the particles along d) · N^(−1/n)

The estimate is the weighted mean Σ wᵢ Xᵢ and covariance Σ wᵢ (Xᵢ − x̄)(Xᵢ − x̄)ᵀ.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from estimator.reference.ukf import Fn


def pf_init(x: np.ndarray, P: np.ndarray, N: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """N equally weighted particles from N(x, P)."""
    X = x + rng.standard_normal((N, x.shape[0])) @ np.linalg.cholesky(P).T
    return X, np.full(N, 1.0 / N)


def pf_predict(X: np.ndarray, fx: Fn, Q: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Propagate each particle with its own process-noise draw."""
    return fx(X) + rng.standard_normal(X.shape) @ np.linalg.cholesky(Q).T


def gaussian_likelihood(hx: Fn, R: np.ndarray) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``lik(z, X)`` for z = h(x) + v, v ~ N(0, R), ``hx`` mapping (N, n) → (N, m).

    Unnormalised: the constant factor cancels in the weights."""
    Ri = np.linalg.inv(R)

    def lik(z: np.ndarray, X: np.ndarray) -> np.ndarray:
        r = z - hx(X)
        return np.exp(-0.5 * np.einsum("ij,jk,ik->i", r, Ri, r))
    return lik


def pf_weight(w: np.ndarray, z: np.ndarray, X: np.ndarray,
              lik: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    """Bayes' rule on the weights; raises if every particle has zero likelihood."""
    w = w * lik(z, X)
    s = w.sum()
    if not s > 0.0:
        raise FloatingPointError("all particle weights are zero")
    return w / s


def effective_sample_size(w: np.ndarray) -> float:
    """ESS = 1 / Σ wᵢ² (N for equal weights, 1 for a single particle)."""
    return float(1.0 / np.sum(w * w))


def systematic_resample(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices (N,) of the particles kept: particle i appears ⌊N wᵢ⌋ or ⌈N wᵢ⌉ times."""
    N = len(w)
    positions = (rng.random() + np.arange(N)) / N
    c = np.cumsum(w)
    c[-1] = 1.0                                   # guard against the sum rounding below 1
    return np.searchsorted(c, positions, side="right")


def roughen(X: np.ndarray, K: float, rng: np.random.Generator) -> np.ndarray:
    """Gordon's roughening: Gaussian jitter scaled by each dimension's spread and N^(−1/n)."""
    N, n = X.shape
    sigma = K * (X.max(axis=0) - X.min(axis=0)) * N ** (-1.0 / n)
    return X + rng.standard_normal(X.shape) * sigma


def pf_update(X: np.ndarray, w: np.ndarray, z: np.ndarray,
              lik: Callable[[np.ndarray, np.ndarray], np.ndarray], rng: np.random.Generator,
              roughening: float = 0.2) -> tuple[np.ndarray, np.ndarray, bool]:
    """Weight, and resample + roughen when ESS < N/2; returns ``(X, w, resampled)``."""
    w = pf_weight(w, z, X, lik)
    if effective_sample_size(w) >= 0.5 * len(w):
        return X, w, False
    X = X[systematic_resample(w, rng)]
    if roughening > 0.0:
        X = roughen(X, roughening, rng)
    return X, np.full(len(w), 1.0 / len(w)), True


def pf_estimate(X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (n,) and covariance (n, n)."""
    xm = w @ X
    A = X - xm
    return xm, (A.T * w) @ A
