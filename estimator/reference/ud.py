"""UD-factored Kalman filter: P = U D Uᵀ, U unit upper triangular, D diagonal (Bierman 1977).

``U`` (n, n) and ``d`` (n,) (the diagonal of D) in float32 or float64; every operation keeps their
dtype. D stays positive by construction, so the covariance the factors stand for is positive
definite however it rounds, which the plain covariance update cannot promise in float32.

Measurement update (Bierman), one scalar zⱼ = hⱼ x + vⱼ at a time (a full R is whitened first by
its Cholesky factor: z' = L⁻¹ z, H' = L⁻¹ H, R' = I):

    f = Uᵀ hᵀ,  b = D f,  α₀ = r
    for j = 1..n:  αⱼ = αⱼ₋₁ + fⱼ bⱼ,  dⱼ ← dⱼ αⱼ₋₁ / αⱼ,  λ = −fⱼ / αⱼ₋₁
                   for i < j:  uᵢⱼ ← uᵢⱼ + bᵢ λ,  bᵢ ← bᵢ + uᵢⱼ(old) bⱼ
    K = b / αₙ,  x ← x + K (z − h x)

Time update (Thornton, modified weighted Gram–Schmidt) of P⁻ = Φ U D Uᵀ Φᵀ + G D_q Gᵀ: the rows of
W = [Φ U, G] are orthogonalised from the last up in the D̃ = diag(D, D_q) inner product,

    for i = n..1:  dᵢ = Σₖ D̃ₖ Wᵢₖ²,  for j < i:  uⱼᵢ = (Σₖ D̃ₖ Wᵢₖ Wⱼₖ) / dᵢ,  Wⱼ ← Wⱼ − uⱼᵢ Wᵢ

A full Q is factored as Q = U_q D_q U_qᵀ and used with G = U_q.
"""

from __future__ import annotations

import numpy as np


def ud_factor(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(U, d)`` with P = U diag(d) Uᵀ, U unit upper triangular (P symmetric positive definite)."""
    n = P.shape[0]
    U = np.eye(n, dtype=P.dtype)
    d = np.zeros(n, dtype=P.dtype)
    for j in range(n - 1, -1, -1):
        d[j] = P[j, j] - np.sum(d[j + 1:] * U[j, j + 1:] ** 2)
        for i in range(j):
            U[i, j] = (P[i, j] - np.sum(d[j + 1:] * U[i, j + 1:] * U[j, j + 1:])) / d[j]
    return U, d


def ud_to_cov(U: np.ndarray, d: np.ndarray) -> np.ndarray:
    """P = U diag(d) Uᵀ."""
    return (U * d) @ U.T


def bierman_scalar(x: np.ndarray, U: np.ndarray, d: np.ndarray, z: float, h: np.ndarray,
                   r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One scalar measurement; returns new ``(x, U, d, K)``."""
    t = d.dtype.type
    U, d = U.copy(), d.copy()
    f = U.T @ h
    b = d * f
    alpha = t(r)
    n = len(d)
    for j in range(n):
        alpha_prev = alpha
        alpha = alpha_prev + f[j] * b[j]
        d[j] = d[j] * (alpha_prev / alpha)
        lam = -f[j] / alpha_prev
        for i in range(j):
            u_old = U[i, j]
            U[i, j] = u_old + b[i] * lam
            b[i] = b[i] + u_old * b[j]
    K = b / alpha
    return x + K * (t(z) - h @ x), U, d, K


def bierman_update(x: np.ndarray, U: np.ndarray, d: np.ndarray, z: np.ndarray, H: np.ndarray,
                   R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vector measurement, processed as whitened scalars; returns ``(x, U, d)``."""
    if np.count_nonzero(R - np.diag(np.diag(R))):
        L = np.linalg.cholesky(R)
        z = np.linalg.solve(L, z)
        H = np.linalg.solve(L, H)
        r = np.ones(len(z), dtype=d.dtype)
    else:
        r = np.diag(R)
    for j in range(len(z)):
        x, U, d, _ = bierman_scalar(x, U, d, z[j], H[j], r[j])
    return x, U, d


def thornton_predict(x: np.ndarray, U: np.ndarray, d: np.ndarray, Phi: np.ndarray, G: np.ndarray,
                     dq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x⁻ = Φ x`` and the UD factors of ``Φ U D Uᵀ Φᵀ + G diag(dq) Gᵀ``; G is (n, r), dq (r,)."""
    n = len(d)
    W = np.concatenate([Phi @ U, G], axis=1)
    dw = np.concatenate([d, dq])
    U_new = np.eye(n, dtype=d.dtype)
    d_new = np.zeros(n, dtype=d.dtype)
    for i in range(n - 1, -1, -1):
        c = dw * W[i]
        d_new[i] = W[i] @ c
        for j in range(i):
            U_new[j, i] = (W[j] @ c) / d_new[i]
            W[j] = W[j] - U_new[j, i] * W[i]
    return Phi @ x, U_new, d_new


def ud_predict(x: np.ndarray, U: np.ndarray, d: np.ndarray, F: np.ndarray,
               Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thornton time update with a full process noise Q (factored as U_q D_q U_qᵀ)."""
    Uq, dq = ud_factor(Q)
    return thornton_predict(x, U, d, F, Uq, dq)
