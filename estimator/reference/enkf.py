"""Ensemble Kalman filter with perturbed observations (Evensen 1994; Burgers et al. 1998).

The ensemble ``E`` is (N, n): one member per row. ``fx``/``hx`` map the whole ensemble at once,
(N, n) → (N, n) / (N, m) (for a linear model ``lambda E: E @ F.T``).
Randomness comes only from the ``numpy.random.Generator`` passed in, so a seed fixes the run.

    predict:  Eᵢ ← f(Eᵢ) + wᵢ,  wᵢ ~ N(0, Q);   then inflation: Eᵢ ← Ē + λ (Eᵢ − Ē)
    update:   Zᵢ = h(Eᵢ),  A = E − Ē,  B = Z − Z̄
              Pxz = Aᵀ B / (N − 1),  S = Bᵀ B / (N − 1) + R,  K = Pxz S⁻¹
              Eᵢ ← Eᵢ + K (z + vᵢ − Zᵢ),  vᵢ ~ N(0, R)    (perturbed observations)

Without the perturbations vᵢ the posterior spread would be (I − KH) P (I − KH)ᵀ, too small by K R Kᵀ:
the tests use that as the wrong filter the Monte Carlo bounds must reject. λ ≥ 1 (multiplicative
inflation) counters the spread lost to sampling in small ensembles; λ = 1 is none.
"""

from __future__ import annotations

import numpy as np

from estimator.reference.ukf import Fn


def enkf_init(x: np.ndarray, P: np.ndarray, N: int, rng: np.random.Generator) -> np.ndarray:
    """N members drawn from N(x, P), shape (N, n)."""
    return x + rng.standard_normal((N, x.shape[0])) @ np.linalg.cholesky(P).T


def ensemble_moments(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sample mean (n,) and unbiased sample covariance (n, n)."""
    xm = E.mean(axis=0)
    A = E - xm
    return xm, A.T @ A / (E.shape[0] - 1)


def enkf_predict(E: np.ndarray, fx: Fn, Q: np.ndarray, rng: np.random.Generator,
                 inflation: float = 1.0) -> np.ndarray:
    """Propagate every member with its own process-noise draw, then inflate about the mean."""
    En = fx(E) + rng.standard_normal(E.shape) @ np.linalg.cholesky(Q).T
    if inflation != 1.0:
        xm = En.mean(axis=0)
        En = xm + inflation * (En - xm)
    return En


def enkf_update(E: np.ndarray, z: np.ndarray, hx: Fn, R: np.ndarray, rng: np.random.Generator,
                perturb: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Perturbed-observation update; returns ``(E⁺, K)``. ``perturb=False`` is the (wrong) unperturbed form."""
    N = E.shape[0]
    Z = hx(E)
    A = E - E.mean(axis=0)
    B = Z - Z.mean(axis=0)
    Pxz = A.T @ B / (N - 1)
    S = B.T @ B / (N - 1) + R
    K = np.linalg.solve(S.T, Pxz.T).T
    D = np.broadcast_to(z, Z.shape)
    if perturb:
        D = D + rng.standard_normal(Z.shape) @ np.linalg.cholesky(R).T
    return E + (D - Z) @ K.T, K
