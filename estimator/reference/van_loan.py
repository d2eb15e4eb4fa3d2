"""Van Loan discretisation: Φ and Q_d from one block matrix exponential, with a compiled Padé expm.

Continuous model ẋ = F x + G w, E[w wᵀ] = Q_c δ(t); over a step dt (Van Loan 1978):

    M = [[−F, G Q_c Gᵀ],          expm(M dt) = [[·, Φ⁻¹ Q_d],
         [ 0,     Fᵀ  ]]                        [0,    Φᵀ  ]]
    Φ = (lower-right block)ᵀ = e^{F dt},   Q_d = Φ · (upper-right block) = ∫₀^dt e^{Fs} G Q_c Gᵀ e^{Fᵀs} ds

``expm_into`` is the scaling-and-squaring Padé(13) of Higham (2005): with θ₁₃ = 5.371920351148152 and
s = max(0, ⌈log₂(‖A‖₁ / θ₁₃)⌉), e^A = (r₁₃(A / 2ˢ))^(2ˢ), r₁₃ = (V − U)⁻¹ (U + V) from the even and
odd parts of the [13/13] Padé numerator. One degree for every norm (a fixed-size kernel: the same
operation count every call), an in-place LU with partial pivoting for the solve, and no allocation:
the caller passes the workspace from :func:`expm_workspace`. ``@njit(cache=True)``, no fastmath;
float32 and float64 compile from this source (the tests check float64 against scipy to 1e-12).
"""

from __future__ import annotations

import numpy as np
from numba import njit

THETA_13 = 5.371920351148152
PADE_13 = np.array([64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
                    1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
                    33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0])
N_WORK = 7


def expm_workspace(N: int, dtype=np.float64) -> tuple[np.ndarray, np.ndarray]:
    """``(work, piv)`` for :func:`expm_into` on N × N matrices: (7, N, N) of dtype, and (N,) int64."""
    return np.zeros((N_WORK, N, N), dtype=dtype), np.zeros(N, dtype=np.int64)


@njit(cache=True)
def _matmul(A, B, out):
    n = A.shape[0]
    for i in range(n):
        for j in range(n):
            s = A.dtype.type(0.0)
            for k in range(n):
                s += A[i, k] * B[k, j]
            out[i, j] = s


@njit(cache=True)
def _lu_solve_inplace(A, B, piv):
    """Solve A X = B; A is overwritten by its LU factors, B by X."""
    n = A.shape[0]
    for k in range(n):
        p = k
        best = abs(A[k, k])
        for i in range(k + 1, n):
            if abs(A[i, k]) > best:
                best = abs(A[i, k])
                p = i
        piv[k] = p
        if p != k:
            for j in range(n):
                t = A[k, j]
                A[k, j] = A[p, j]
                A[p, j] = t
                t = B[k, j]
                B[k, j] = B[p, j]
                B[p, j] = t
        for i in range(k + 1, n):
            f = A[i, k] / A[k, k]
            A[i, k] = f
            for j in range(k + 1, n):
                A[i, j] -= f * A[k, j]
            for j in range(n):
                B[i, j] -= f * B[k, j]
    for j in range(n):
        for i in range(n - 1, -1, -1):
            s = B[i, j]
            for k in range(i + 1, n):
                s -= A[i, k] * B[k, j]
            B[i, j] = s / A[i, i]


@njit(cache=True)
def expm_into(A, out, work, piv, b):
    """``out = e^A`` for square A (N, N); ``work``/``piv`` from expm_workspace, ``b`` = PADE_13."""
    n = A.shape[0]
    norm1 = 0.0
    for j in range(n):
        c = 0.0
        for i in range(n):
            c += abs(A[i, j])
        norm1 = max(norm1, c)
    s = 0
    if norm1 > THETA_13:
        s = int(np.ceil(np.log2(norm1 / THETA_13)))
    scale = 0.5 ** s
    As, A2, A4, A6, U, V, T = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    for i in range(n):
        for j in range(n):
            As[i, j] = A[i, j] * scale
    _matmul(As, As, A2)
    _matmul(A2, A2, A4)
    _matmul(A4, A2, A6)
    # U = As · [A6 (b13 A6 + b11 A4 + b9 A2) + b7 A6 + b5 A4 + b3 A2 + b1 I]
    for i in range(n):
        for j in range(n):
            T[i, j] = b[13] * A6[i, j] + b[11] * A4[i, j] + b[9] * A2[i, j]
    _matmul(A6, T, V)
    for i in range(n):
        for j in range(n):
            V[i, j] += b[7] * A6[i, j] + b[5] * A4[i, j] + b[3] * A2[i, j]
        V[i, i] += b[1]
    _matmul(As, V, U)
    # V = A6 (b12 A6 + b10 A4 + b8 A2) + b6 A6 + b4 A4 + b2 A2 + b0 I
    for i in range(n):
        for j in range(n):
            T[i, j] = b[12] * A6[i, j] + b[10] * A4[i, j] + b[8] * A2[i, j]
    _matmul(A6, T, V)
    for i in range(n):
        for j in range(n):
            V[i, j] += b[6] * A6[i, j] + b[4] * A4[i, j] + b[2] * A2[i, j]
        V[i, i] += b[0]
    # (V − U) X = (V + U): T holds V − U (then its LU), out holds V + U (then X)
    for i in range(n):
        for j in range(n):
            T[i, j] = V[i, j] - U[i, j]
            out[i, j] = V[i, j] + U[i, j]
    _lu_solve_inplace(T, out, piv)
    for _ in range(s):
        _matmul(out, out, T)
        for i in range(n):
            for j in range(n):
                out[i, j] = T[i, j]


@njit(cache=True)
def van_loan_into(F, GQGt, dt, Phi, Qd, M, E, work, piv, b):
    """Φ (n, n) and Q_d (n, n) for continuous F and G Q_c Gᵀ over dt; M, E are (2n, 2n) scratch."""
    n = F.shape[0]
    for i in range(2 * n):
        for j in range(2 * n):
            M[i, j] = 0.0
    for i in range(n):
        for j in range(n):
            M[i, j] = -F[i, j] * dt
            M[i, n + j] = GQGt[i, j] * dt
            M[n + i, n + j] = F[j, i] * dt
    expm_into(M, E, work, piv, b)
    for i in range(n):
        for j in range(n):
            Phi[i, j] = E[n + j, n + i]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += Phi[i, k] * E[k, n + j]
            Qd[i, j] = s


def expm(A: np.ndarray) -> np.ndarray:
    """Convenience wrapper: a new array e^A (allocates; use expm_into in a loop)."""
    out = np.empty_like(A)
    work, piv = expm_workspace(A.shape[0], A.dtype)
    expm_into(A, out, work, piv, PADE_13.astype(A.dtype))
    return out


def van_loan(F: np.ndarray, G: np.ndarray, Qc: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Convenience wrapper: ``(Φ, Q_d)`` for ẋ = F x + G w, E[w wᵀ] = Q_c δ (allocates)."""
    n = F.shape[0]
    Phi, Qd = np.empty_like(F), np.empty_like(F)
    M, E = np.empty((2 * n, 2 * n), F.dtype), np.empty((2 * n, 2 * n), F.dtype)
    work, piv = expm_workspace(2 * n, F.dtype)
    van_loan_into(F, G @ Qc @ G.T, dt, Phi, Qd, M, E, work, piv, PADE_13.astype(F.dtype))
    return Phi, 0.5 * (Qd + Qd.T)
