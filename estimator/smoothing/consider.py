"""Schmidt "consider" update: selected error states shape gains and covariance, never the estimate.

For a measurement with innovation y (m), Jacobian H (m×n) and noise R (m×m) on an error state
whose indices ``consider`` (mask, n) are consider parameters (for example the magnetometer body
bias or the GNSS lever arm)::

    S   = H P Hᵀ + R                 (Cholesky, never an inverse)
    K   = P Hᵀ S⁻¹, then K[c, :] = 0 for every consider index c  (the Schmidt gain K_s)
    dx  = K_s y                      (consider entries stay 0: the parameter is never updated)
    P⁺  = (I − K_s H) P (I − K_s H)ᵀ + K_s R K_sᵀ
        = P − K_s H P − P Hᵀ K_sᵀ + K_s S K_sᵀ      (Joseph form, valid for any gain)

The short form (I − K_s H) P is only right for the optimal gain: with zeroed rows it leaves
P[c, x] at its prior value while P[x, c] is updated, so it is not even symmetric, and its
cross-covariances are wrong (tests/test_consider.py shows it by Monte Carlo). P[c, c] is
unchanged by a consider update, which is the point: the parameter's uncertainty stays in P.

Compiled (``@njit(cache=True)``), allocation-free given the work arrays; dtype-generic.
"""

import numpy as np
from numba import njit

from estimator.core.update import cholesky_inplace, cholesky_solve


@njit(cache=True)
def schmidt_update(P, y, H, R, consider, dx, HP, Kt, S, u):
    """Consider update in place on P (n×n); dx (n) receives K_s y. Returns False if S is not PD.

    Shapes: y (m), H (m×n), R (m×m), consider (n) bool, HP and Kt (m×n), S (m×m), u (m).
    """
    n = P.shape[0]
    m = y.shape[0]
    zero = P.dtype.type(0.0)
    for i in range(m):
        for j in range(n):
            s = zero
            for k in range(n):
                s += H[i, k] * P[k, j]
            HP[i, j] = s
    for i in range(m):
        for k in range(m):
            s = R[i, k]
            for j in range(n):
                s += HP[i, j] * H[k, j]
            S[i, k] = s
    if not cholesky_inplace(S, m):
        return False
    for j in range(n):
        for i in range(m):
            u[i] = HP[i, j]
        cholesky_solve(S, m, u)
        for i in range(m):
            Kt[i, j] = zero if consider[j] else u[i]
    for j in range(n):
        s = zero
        for i in range(m):
            s += Kt[i, j] * y[i]
        dx[j] = s
    # rebuild S = H P Hᵀ + R for K_s S K_sᵀ (its Cholesky factor overwrote the lower triangle)
    for i in range(m):
        for k in range(m):
            s = R[i, k]
            for j in range(n):
                s += HP[i, j] * H[k, j]
            S[i, k] = s
    # P⁺[a,b] = P − Kᵀ[:,a]·HP[:,b] − HP[:,a]·Kᵀ[:,b] + Kᵀ[:,a]ᵀ S Kᵀ[:,b], upper triangle mirrored
    for a in range(n):
        for i in range(m):
            s = zero
            for k in range(m):
                s += S[i, k] * Kt[k, a]
            u[i] = s                      # (S K_sᵀ)[:, a]
        for b in range(a, n):
            s = P[a, b]
            for i in range(m):
                s += -Kt[i, a] * HP[i, b] - HP[i, a] * Kt[i, b] + Kt[i, b] * u[i]
            P[a, b] = s
    for a in range(n):
        for b in range(a + 1, n):
            P[b, a] = P[a, b]
    return True


def consider_update(P, y, H, R, consider):
    """NumPy convenience around ``schmidt_update``: returns (dx, P⁺) without touching the inputs."""
    P = np.array(P, np.float64, copy=True)
    y = np.ascontiguousarray(y, np.float64)
    H = np.ascontiguousarray(np.atleast_2d(H), np.float64)
    R = np.ascontiguousarray(np.atleast_2d(R), np.float64)
    m, n = H.shape
    mask = np.zeros(n, np.bool_)
    mask[np.asarray(consider, np.int64)] = True
    dx = np.zeros(n)
    if not schmidt_update(P, y, H, R, mask, dx, np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, m)), np.zeros(m)):
        raise ValueError("innovation covariance is not positive definite")
    return dx, P
