"""Unscented and cubature Kalman filters (additive noise), as functions over a :class:`PointSet`.

``fx(x) -> x'`` and ``hx(x) -> z`` act on one point (shape (n,) → (n,) / (m,)); pass a lambda to
bind dt or other arguments. Shapes and return conventions as in ``kf``.

    predict:  X = σ(x, P),  Yᵢ = f(Xᵢ),  x⁻ = Σ Wmᵢ Yᵢ,  P⁻ = Σ Wcᵢ (Yᵢ − x⁻)(·)ᵀ + Q
    update:   X = σ(x⁻, P⁻) (fresh points, as FilterPy's UKF and the CKF paper do),  Zᵢ = h(Xᵢ)
              ẑ = Σ Wmᵢ Zᵢ,  S = Σ Wcᵢ (Zᵢ − ẑ)(·)ᵀ + R,  Pxz = Σ Wcᵢ (Xᵢ − x⁻)(Zᵢ − ẑ)ᵀ
              K = Pxz S⁻¹,  x⁺ = x⁻ + K (z − ẑ),  P⁺ = P⁻ − K S Kᵀ

The CKF is this filter with ``cubature_points(n)``; the UKF with ``merwe_points(n, α, β, κ)``.
On a linear system both reproduce the KF exactly.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from estimator.reference.sigma_points import (
    PointSet,
    cross_covariance,
    sigma_points,
    unscented_transform,
)

Fn = Callable[[np.ndarray], np.ndarray]


def propagate(fn: Fn, X: np.ndarray) -> np.ndarray:
    """Apply ``fn`` to every row of ``X``."""
    return np.array([fn(p) for p in X], dtype=X.dtype)


def ukf_predict(x: np.ndarray, P: np.ndarray, fx: Fn, Q: np.ndarray, ps: PointSet,
                central_form: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time update; returns ``(x⁻, P⁻, Y)`` with ``Y`` the propagated points (N, n)."""
    Y = propagate(fx, sigma_points(ps, x, P))
    x_prior, P_prior = unscented_transform(ps, Y, Q, central_form)
    return x_prior, P_prior, Y


def ukf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, hx: Fn, R: np.ndarray, ps: PointSet,
               points: np.ndarray | None = None,
               central_form: bool | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update; returns ``(x⁺, P⁺, K)``.

    ``points`` replaces the fresh points ``σ(x⁻, P⁻)``: pass the propagated points from
    ``ukf_predict`` to reproduce FilterPy's ``CubatureKalmanFilter``, which reuses them (so its S and
    Pxz leave out Q; it equals the KF only when Q = 0).
    """
    X = sigma_points(ps, x, P) if points is None else points
    Z = propagate(hx, X)
    z_hat, S = unscented_transform(ps, Z, R, central_form)
    Pxz = cross_covariance(ps, X, x, Z, z_hat)
    K = np.linalg.solve(S.T, Pxz.T).T
    return x + K @ (z - z_hat), P - K @ S @ K.T, K
