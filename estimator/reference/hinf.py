"""Discrete H∞ filter in Simon's form (Optimal State Estimation, 2006, §11.3), predictor form.

Shapes as in ``kf``; ``S_bar`` (n, n) weights the estimation error the filter bounds, θ = 1/γ²:

    L = (I − θ S̄ P + Hᵀ R⁻¹ H P)⁻¹                     (n × n: every term is n × n)
    K = P L Hᵀ R⁻¹
    x̂ₖ₊₁ = F x̂ₖ + F K (zₖ − H x̂ₖ)
    Pₖ₊₁ = F P L Fᵀ + Q

It exists only while ``P⁻¹ − θ S̄ + Hᵀ R⁻¹ H`` is positive definite; :func:`hinf_step` raises
otherwise. θ = 0 (γ → ∞) is the Kalman filter in predictor form, ``K = P Hᵀ (H P Hᵀ + R)⁻¹``.

(Some texts print the gain with an m × m matrix added to an n × n one; that does not type-check.
This is the n × n form FilterPy also uses; FilterPy's class stores θ in its ``gamma`` attribute, its
``update`` applies ``F K`` to x without the F x̂ term, and its ``predict`` then multiplies x by F
again, so it agrees with this filter only when F = I; see tests/test_reference_robust.py.)
"""

from __future__ import annotations

import numpy as np


class HInfinityConditionError(ArithmeticError):
    """P⁻¹ − θ S̄ + Hᵀ R⁻¹ H is not positive definite: no H∞ filter with this γ."""


def hinf_step(x: np.ndarray, P: np.ndarray, z: np.ndarray, F: np.ndarray, H: np.ndarray,
              Q: np.ndarray, R: np.ndarray, S_bar: np.ndarray,
              theta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One H∞ step from the prior (x̂ₖ, Pₖ) with measurement zₖ; returns ``(x̂ₖ₊₁, Pₖ₊₁, K)``."""
    n = P.shape[0]
    HtRi = np.linalg.solve(R, H).T                       # Hᵀ R⁻¹
    cond = np.linalg.inv(P) - theta * S_bar + HtRi @ H
    if np.linalg.eigvalsh(0.5 * (cond + cond.T)).min() <= 0.0:
        raise HInfinityConditionError(f"theta={theta} too large for this P")
    L = np.linalg.inv(np.eye(n) - theta * S_bar @ P + HtRi @ H @ P)
    K = P @ L @ HtRi
    x_next = F @ x + F @ K @ (z - H @ x)
    P_next = F @ P @ L @ F.T + Q
    return x_next, 0.5 * (P_next + P_next.T), K
