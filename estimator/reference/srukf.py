"""Square-root UKF (van der Merwe & Wan 2001): the filter carries ``L``, a lower factor with P = L Lᵀ.

Same ``fx``/``hx``/``PointSet`` conventions as ``ukf``; float32 and float64 run from this one source
(the dtype of ``x`` and ``L``). The factor is never squared up into P:

    predict:  Yᵢ = f(Xᵢ),  x⁻ = Σ Wmᵢ Yᵢ
              L⁻ = qr([√Wc₁ (Y₁..₂ₙ − x⁻), √Q])ᵀ          (lower triangle of the R factor, transposed)
              L⁻ = cholupdate(L⁻, Y₀ − x⁻, Wc₀)          (an update, or a downdate when Wc₀ < 0)
    update:   Zᵢ = h(Xᵢ),  Lz = qr([√Wc₁ (Z − ẑ), √R])ᵀ, cholupdate(Lz, Z₀ − ẑ, Wc₀)
              K = Pxz Lz⁻ᵀ Lz⁻¹                           (two triangular solves)
              form="downdate": L⁺ = L⁻ downdated by each column of K Lz (the paper's update)
              form="joseph":   L⁺ = qr([√Wcᵢ (Xᵢ − x⁻ − K (Zᵢ − ẑ)), K √R])ᵀ  (+ cholupdate for Wc₀)

The Joseph form needs no downdate in the measurement update, so it cannot fail there; both equal
``P⁻ − K S Kᵀ`` in exact arithmetic. ``√Q`` and ``√R`` are the lower Cholesky factors.
"""

from __future__ import annotations

import numpy as np

from estimator.reference.sigma_points import PointSet, sigma_points, weights
from estimator.reference.ukf import Fn, propagate


class FactorError(ArithmeticError):
    """A Cholesky downdate would leave a non-positive pivot: the factor is no longer valid."""


def cholupdate(L: np.ndarray, v: np.ndarray, weight: float) -> np.ndarray:
    """Lower factor of ``L Lᵀ + weight · v vᵀ`` (a rank-1 update, or a downdate for weight < 0).

    Returns a new array of L's dtype; raises :class:`FactorError` when a downdate's pivot is ≤ 0.
    """
    L = L.copy()
    t = L.dtype.type
    sign = t(1.0) if weight >= 0.0 else t(-1.0)
    v = (v * t(np.sqrt(abs(weight)))).astype(L.dtype)
    n = L.shape[0]
    for k in range(n):
        Lkk = L[k, k]
        r2 = Lkk * Lkk + sign * v[k] * v[k]
        if not r2 > 0.0:
            raise FactorError(f"downdate pivot {k} is {r2:.3g}")
        r = np.sqrt(r2)
        c = r / Lkk
        s = v[k] / Lkk
        L[k, k] = r
        if k + 1 < n:
            L[k + 1:, k] = (L[k + 1:, k] + sign * s * v[k + 1:]) / c
            v[k + 1:] = c * v[k + 1:] - s * L[k + 1:, k]
    return L


def qr_lower(A: np.ndarray) -> np.ndarray:
    """Lower triangular L with ``L Lᵀ = A Aᵀ`` for A of shape (n, k ≥ n), from ``qr(Aᵀ)``.

    Signs are fixed so the diagonal is ≥ 0 (the Cholesky factor's convention).
    """
    R = np.linalg.qr(A.T, mode="r")
    L = R.T
    s = np.where(np.diag(L) < 0.0, -1.0, 1.0).astype(L.dtype)
    return L * s


def _factor(ps: PointSet, Y: np.ndarray, ybar: np.ndarray, noise_L: np.ndarray) -> np.ndarray:
    Wm, Wc = weights(ps, Y.dtype)
    i0 = 1 if ps.central else 0
    D = (Y[i0:] - ybar).T * np.sqrt(Wc[i0:])
    L = qr_lower(np.concatenate([D, noise_L], axis=1))
    if ps.central and Wc[0] != 0.0:
        L = cholupdate(L, Y[0] - ybar, float(Wc[0]))
    return L


def srukf_predict(x: np.ndarray, L: np.ndarray, fx: Fn, LQ: np.ndarray,
                  ps: PointSet) -> tuple[np.ndarray, np.ndarray]:
    """Time update of ``(x, L)`` with process-noise factor ``LQ`` (Q = LQ LQᵀ)."""
    Y = propagate(fx, sigma_points(ps, x, L=L))
    Wm, _ = weights(ps, Y.dtype)
    x_prior = Wm @ Y
    return x_prior, _factor(ps, Y, x_prior, LQ)


def srukf_update(x: np.ndarray, L: np.ndarray, z: np.ndarray, hx: Fn, LR: np.ndarray,
                 ps: PointSet, form: str = "joseph") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update with noise factor ``LR`` (R = LR LRᵀ); returns ``(x⁺, L⁺, K)``."""
    X = sigma_points(ps, x, L=L)
    Z = propagate(hx, X)
    Wm, Wc = weights(ps, X.dtype)
    z_hat = Wm @ Z
    Lz = _factor(ps, Z, z_hat, LR)
    Pxz = ((X - x).T * Wc) @ (Z - z_hat)
    # K = Pxz (Lz Lzᵀ)⁻¹ via Lz⁻¹ then Lz⁻ᵀ (triangular, so solve is exact up to rounding)
    Kt = np.linalg.solve(Lz.T, np.linalg.solve(Lz, Pxz.T))
    K = Kt.T
    x_post = x + K @ (z - z_hat)
    if form == "downdate":
        U = K @ Lz
        L_post = L
        for j in range(U.shape[1]):
            L_post = cholupdate(L_post, U[:, j], -1.0)
    elif form == "joseph":
        E = (X - x) - (Z - z_hat) @ K.T               # row i: Xᵢ − x⁻ − K (Zᵢ − ẑ)
        L_post = _factor(ps, E, np.zeros_like(x), K @ LR)
    else:
        raise ValueError(f"form must be 'joseph' or 'downdate', got {form!r}")
    return x_post, L_post, K
