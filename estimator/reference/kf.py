"""Linear Kalman filter: predict and Joseph-form update (the reference the others are checked against).

Conventions: column state ``x`` of shape (n,), covariance ``P`` (n, n), measurement ``z`` (m,),
``H`` (m, n), ``R`` (m, m), ``F`` (n, n), ``Q`` (n, n). Every function returns new arrays and never
changes its arguments. The dtype of the result is the dtype of ``x`` and ``P`` (float32 or float64).

    predict:  x⁻ = F x (+ B u),          P⁻ = F P Fᵀ + Q
    update:   y = z − H x⁻,  S = H P⁻ Hᵀ + R,  K = P⁻ Hᵀ S⁻¹
              x⁺ = x⁻ + K y,  P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ   (Joseph form)
"""

from __future__ import annotations

import numpy as np


def kf_predict(x: np.ndarray, P: np.ndarray, F: np.ndarray, Q: np.ndarray,
               B: np.ndarray | None = None, u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Time update: ``(F x + B u, F P Fᵀ + Q)``."""
    x_prior = F @ x
    if B is not None and u is not None:
        x_prior = x_prior + B @ u
    P_prior = F @ P @ F.T + Q
    return x_prior, P_prior


def kf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray, R: np.ndarray,
              joseph: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measurement update; returns ``(x⁺, P⁺, K)``.

    ``joseph=False`` gives the short form ``P⁺ = (I − K H) P⁻``: the same in exact arithmetic, kept so
    that the float32 stress tests can show what it loses.
    """
    y = z - H @ x
    S = H @ P @ H.T + R
    K = np.linalg.solve(S.T, (P @ H.T).T).T       # P Hᵀ S⁻¹ without forming S⁻¹
    x_post = x + K @ y
    I_KH = np.eye(P.shape[0], dtype=P.dtype) - K @ H
    if joseph:
        P_post = I_KH @ P @ I_KH.T + K @ R @ K.T
    else:
        P_post = I_KH @ P
    return x_post, P_post, K


def kf_filter(x0: np.ndarray, P0: np.ndarray, zs: np.ndarray, F: np.ndarray, H: np.ndarray,
              Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run predict-then-update over ``zs`` (T, m), as FilterPy's ``batch_filter`` does.

    Returns ``(xs, Ps, xs_prior, Ps_prior)`` of shapes (T, n), (T, n, n), (T, n), (T, n, n): the
    posteriors after each measurement and the priors just before it.
    """
    T, n = len(zs), x0.shape[0]
    xs = np.empty((T, n), dtype=x0.dtype)
    Ps = np.empty((T, n, n), dtype=P0.dtype)
    xs_prior = np.empty_like(xs)
    Ps_prior = np.empty_like(Ps)
    x, P = x0, P0
    for k in range(T):
        x, P = kf_predict(x, P, F, Q)
        xs_prior[k], Ps_prior[k] = x, P
        x, P, _ = kf_update(x, P, zs[k], H, R)
        xs[k], Ps[k] = x, P
    return xs, Ps, xs_prior, Ps_prior
