"""Information filter: the Kalman filter carried as ``Y = P⁻¹`` and ``y = P⁻¹ x``.

Shapes as in ``kf``. The measurement update is a plain sum, which is why the form is the natural
one for fusing many independent measurements and for starting from no information (``Y = 0``):

    update:   Y⁺ = Y⁻ + Hᵀ R⁻¹ H,      y⁺ = y⁻ + Hᵀ R⁻¹ z
    predict:  M = F⁻ᵀ Y F⁻¹,  C = M (M + Q⁻¹)⁻¹
              Y⁻ = (I − C) M,           y⁻ = (I − C) F⁻ᵀ y

The predict is the Woodbury form of ``Y⁻ = (F Y⁻¹ Fᵀ + Q)⁻¹``: it needs F and Q invertible but not Y,
so ``Y = 0`` propagates to ``Y⁻ = 0``.
"""

from __future__ import annotations

import numpy as np


def info_from_moments(x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(y, Y) = (P⁻¹ x, P⁻¹)``."""
    Y = np.linalg.inv(P)
    return Y @ x, Y


def moments_from_info(y: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(x, P) = (Y⁻¹ y, Y⁻¹)``; Y must be invertible."""
    P = np.linalg.inv(Y)
    return P @ y, P


def info_update(y: np.ndarray, Y: np.ndarray, z: np.ndarray, H: np.ndarray,
                R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add the measurement's information: ``(y + Hᵀ R⁻¹ z, Y + Hᵀ R⁻¹ H)``."""
    HtRi = np.linalg.solve(R, H).T                  # Hᵀ R⁻¹ (R symmetric)
    return y + HtRi @ z, Y + HtRi @ H


def info_predict(y: np.ndarray, Y: np.ndarray, F: np.ndarray,
                 Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time update in information form (see the module docstring)."""
    n = Y.shape[0]
    Fi = np.linalg.inv(F)
    M = Fi.T @ Y @ Fi
    C = np.linalg.solve((M + np.linalg.inv(Q)).T, M.T).T   # M (M + Q⁻¹)⁻¹
    I_C = np.eye(n, dtype=Y.dtype) - C
    Y_prior = I_C @ M
    Y_prior = 0.5 * (Y_prior + Y_prior.T)
    return I_C @ (Fi.T @ y), Y_prior
