"""Fixed-lag Kalman smoother: x̂ₖ₋ᵢ|ₖ for i = 0..L, exactly (Simon 2006, §9.3, in predict-then-update order).

Besides the filter's prior (x⁻ₖ, P⁻ₖ) the smoother keeps, for every lagged step j in the window, its
current estimate x̂ⱼ, covariance Pⱼ and the cross-covariance Σⱼ = E[eⱼ (e⁻ₖ)ᵀ] with the current prior
error (Σₖ = P⁻ₖ). Measurement zₖ, with y = zₖ − H x⁻ₖ, S = H P⁻ₖ Hᵀ + R, K = P⁻ₖ Hᵀ S⁻¹:

    Gⱼ = Σⱼ Hᵀ S⁻¹,   x̂ⱼ ← x̂ⱼ + Gⱼ y,   Pⱼ ← Pⱼ − Gⱼ S Gⱼᵀ,   Σⱼ ← Σⱼ (I − K H)ᵀ
    predict (x⁻ₖ₊₁ = F x̂ₖ, P⁻ₖ₊₁ = F Pₖ Fᵀ + Q):   Σⱼ ← Σⱼ Fᵀ, and step k+1 enters with Σ = P⁻ₖ₊₁

(j = k is the filter itself: Gₖ = K.) The oldest entry leaves the window once it has seen L later
measurements: that is the lagged output x̂ₖ₋L|ₖ. With L ≥ T − 1 the window is the whole run and
the result is the RTS smoother's.

FilterPy's ``FixedLagSmoother`` is not this recursion: it starts the lagged gains from the posterior
P instead of Σ, uses (F − K H)ᵀ for (I − K H)ᵀ Fᵀ, and iterates them at a fixed step instead of
carrying them in time, so its output differs from x̂ₖ₋L|ₖ (tests/test_reference_smoothers.py).
"""

from __future__ import annotations

import numpy as np


def fixed_lag_smooth(x0: np.ndarray, P0: np.ndarray, zs: np.ndarray, F: np.ndarray, H: np.ndarray,
                     Q: np.ndarray, R: np.ndarray, lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Run over ``zs`` (T, m); returns ``(xs, Ps)`` with xs[k] = x̂ₖ|min(k+L, T−1)."""
    T, n = len(zs), x0.shape[0]
    xs_out = np.empty((T, n), dtype=x0.dtype)
    Ps_out = np.empty((T, n, n), dtype=P0.dtype)
    win: list[list] = []                      # [step, x̂ⱼ, Pⱼ, Σⱼ], oldest first
    x, P = x0, P0
    I = np.eye(n, dtype=P0.dtype)
    for k in range(T):
        x, P = F @ x, F @ P @ F.T + Q
        for e in win:
            e[3] = e[3] @ F.T
        win.append([k, x, P, P])
        y = zs[k] - H @ x
        S = H @ P @ H.T + R
        K = np.linalg.solve(S.T, (P @ H.T).T).T
        I_KH_T = (I - K @ H).T
        for e in win:
            G = np.linalg.solve(S.T, (e[3] @ H.T).T).T
            e[1] = e[1] + G @ y
            e[2] = e[2] - G @ S @ G.T
            e[3] = e[3] @ I_KH_T
        x, P = win[-1][1], win[-1][2]
        if len(win) > lag:
            j, xj, Pj, _ = win.pop(0)
            xs_out[j], Ps_out[j] = xj, Pj
    for j, xj, Pj, _ in win:
        xs_out[j], Ps_out[j] = xj, Pj
    return xs_out, Ps_out
