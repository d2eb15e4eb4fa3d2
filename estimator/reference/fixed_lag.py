"""Fixed-lag Kalman smoother: x̂ₖ₋ᵢ|ₖ for i = 0..L, exactly (Simon 2006, §9.3, in predict-then-update order).

Besides the filter's prior (x⁻ₖ, P⁻ₖ) the smoother keeps, for every lagged step j in the window, its
current estimate x̂ⱼ, covariance Pⱼ and the cross-covariance Σⱼ = E[eⱼ (e⁻ₖ)ᵀ] with the current prior
error (Σₖ = P⁻ₖ). Measurement zₖ, with y = zₖ − H x⁻ₖ, S = H P⁻ₖ Hᵀ + R, K = P⁻ₖ Hᵀ S⁻¹:

    Gⱼ = Σⱼ Hᵀ S⁻¹,   x̂ⱼ ← x̂ⱼ + Gⱼ y,   Pⱼ ← Pⱼ − Gⱼ S Gⱼᵀ,   Σⱼ ← Σⱼ (I − K H)ᵀ
    predict (x⁻ₖ₊₁ = F x̂ₖ, P⁻ₖ₊₁ = F Pₖ Fᵀ + Q):   Σⱼ ← Σⱼ Fᵀ, and step k+1 enters with Σ = P⁻ₖ₊₁

(j = k is the filter itself: Gₖ = K.) The oldest entry leaves the window once it has seen L later
measurements: that is the lagged output x̂ₖ₋L|ₖ. With L ≥ T − 1 the window is the whole run and
the result is the RTS smoother's.

FilterPy 2.0's ``FixedLagSmoother`` is not this recursion: its first gain is P⁺ Hᵀ S⁻¹ (posterior P)
instead of K, so even its newest estimate is not the filter's; it uses (F − K H)ᵀ for (I − K H)ᵀ Fᵀ,
and it iterates the lagged gains at a fixed step instead of carrying Σⱼ in time. Its N-step output
(N measurements counting the step's own) is neither x̂ₖ₋N|ₖ nor x̂ₖ₋N₊₁|ₖ: on the test system it is
4–17 % off both (tests/test_reference_smoothers.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LagEntry:
    """One step in the window: its index, estimate x̂ⱼ (n,), covariance Pⱼ and cross-covariance Σⱼ."""
    step: int
    x: np.ndarray
    P: np.ndarray
    Sigma: np.ndarray


def fixed_lag_step(window: list[LagEntry], k: int, x: np.ndarray, P: np.ndarray, z: np.ndarray, F: np.ndarray,
                   H: np.ndarray, Q: np.ndarray, R: np.ndarray,
                   lag: int) -> tuple[list[LagEntry], np.ndarray, np.ndarray, LagEntry | None]:
    """One online step: step k's measurement z, from the filter posterior (x, P) of step k − 1.

    Returns ``(window, x⁺, P⁺, out)``: the new window (a new list; entries are replaced, not changed),
    the filter posterior at this step, and the entry that left the window with its L later
    measurements, x̂ₖ₋L|ₖ (None while the window is filling).
    """
    n = x.shape[0]
    x_prior, P_prior = F @ x, F @ P @ F.T + Q
    entries = [LagEntry(e.step, e.x, e.P, e.Sigma @ F.T) for e in window]
    entries.append(LagEntry(k, x_prior, P_prior, P_prior))
    y = z - H @ x_prior
    S = H @ P_prior @ H.T + R
    K = np.linalg.solve(S.T, (P_prior @ H.T).T).T
    I_KH_T = (np.eye(n, dtype=P.dtype) - K @ H).T
    new = []
    for e in entries:
        G = np.linalg.solve(S.T, (e.Sigma @ H.T).T).T
        new.append(LagEntry(e.step, e.x + G @ y, e.P - G @ S @ G.T, e.Sigma @ I_KH_T))
    x_post, P_post = new[-1].x, new[-1].P
    out = new.pop(0) if len(new) > lag else None
    return new, x_post, P_post, out


def fixed_lag_smooth(x0: np.ndarray, P0: np.ndarray, zs: np.ndarray, F: np.ndarray, H: np.ndarray,
                     Q: np.ndarray, R: np.ndarray, lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Run :func:`fixed_lag_step` over ``zs`` (T, m); returns ``(xs, Ps)`` with xs[k] = x̂ₖ|min(k+L, T−1)."""
    T, n = len(zs), x0.shape[0]
    xs_out = np.empty((T, n), dtype=x0.dtype)
    Ps_out = np.empty((T, n, n), dtype=P0.dtype)
    window: list[LagEntry] = []
    x, P = x0, P0
    for k in range(T):
        window, x, P, out = fixed_lag_step(window, k, x, P, zs[k], F, H, Q, R, lag)
        if out is not None:
            xs_out[out.step], Ps_out[out.step] = out.x, out.P
    for e in window:
        xs_out[e.step], Ps_out[e.step] = e.x, e.P
    return xs_out, Ps_out
