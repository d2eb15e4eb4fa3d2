"""Rauch–Tung–Striebel smoothers: linear (RTS) and unscented (URTSS, Särkkä 2008).

Inputs are a forward filter's posteriors ``xs`` (T, n), ``Ps`` (T, n, n). ``Fs[k]``/``Qs[k]`` take
step k to step k+1 (a single (n, n) matrix is used for every step), as in FilterPy's ``rts_smoother``.
Backward pass, k = T−2 … 0:

    linear:    x⁻ = F xₖ,  P⁻ = F Pₖ Fᵀ + Q,  Cₖ = Pₖ Fᵀ (P⁻)⁻¹
    unscented: X = σ(xₖ, Pₖ), Yᵢ = f(Xᵢ), x⁻ = Σ Wmᵢ Yᵢ, P⁻ = Σ Wcᵢ (Yᵢ − x⁻)(·)ᵀ + Q,
               Cₖ = [Σ Wcᵢ (Xᵢ − xₖ)(Yᵢ − x⁻)ᵀ] (P⁻)⁻¹
    both:      xₖˢ = xₖ + Cₖ (xₖ₊₁ˢ − x⁻),  Pₖˢ = Pₖ + Cₖ (Pₖ₊₁ˢ − P⁻) Cₖᵀ

(P⁻)⁻¹ is never formed: Cₖ solves P⁻ Cₖᵀ = (cross-covariance)ᵀ.
"""

from __future__ import annotations

import numpy as np

from estimator.reference.sigma_points import PointSet, cross_covariance, sigma_points, unscented_transform
from estimator.reference.ukf import Fn, propagate


def _per_step(M: np.ndarray, T: int) -> np.ndarray:
    M = np.asarray(M)
    return np.broadcast_to(M, (T,) + M.shape) if M.ndim == 2 else M


def rts_smooth(xs: np.ndarray, Ps: np.ndarray, Fs: np.ndarray,
               Qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear RTS; returns ``(xs_smooth, Ps_smooth, Cs)`` with Cs (T, n, n) the smoother gains."""
    T = len(xs)
    Fs, Qs = _per_step(Fs, T), _per_step(Qs, T)
    x, P = xs.copy(), Ps.copy()
    C = np.zeros_like(Ps)
    for k in range(T - 2, -1, -1):
        F = Fs[k]
        x_pred = F @ xs[k]
        P_pred = F @ Ps[k] @ F.T + Qs[k]
        C[k] = np.linalg.solve(P_pred, F @ Ps[k]).T
        x[k] = xs[k] + C[k] @ (x[k + 1] - x_pred)
        P[k] = Ps[k] + C[k] @ (P[k + 1] - P_pred) @ C[k].T
    return x, P, C


def urts_smooth(xs: np.ndarray, Ps: np.ndarray, fx: Fn, Qs: np.ndarray,
                ps: PointSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unscented RTS with process model ``fx`` (one point → one point); returns ``(xs, Ps, Cs)``."""
    T = len(xs)
    Qs = _per_step(Qs, T)
    x, P = xs.copy(), Ps.copy()
    C = np.zeros_like(Ps)
    for k in range(T - 2, -1, -1):
        X = sigma_points(ps, xs[k], Ps[k])
        Y = propagate(fx, X)
        x_pred, P_pred = unscented_transform(ps, Y, Qs[k])
        Pxy = cross_covariance(ps, X, xs[k], Y, x_pred)
        C[k] = np.linalg.solve(P_pred, Pxy.T).T
        x[k] = xs[k] + C[k] @ (x[k + 1] - x_pred)
        P[k] = Ps[k] + C[k] @ (P[k + 1] - P_pred) @ C[k].T
    return x, P, C
