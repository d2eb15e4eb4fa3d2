"""Compiled UD kernels: the Bierman update and Thornton time update of ``ud`` over preallocated arrays.

Same equations as ``estimator.reference.ud`` (see there), written as ``@njit(cache=True)`` loops that
change their arguments in place and allocate nothing, so a filter kernel can call them per step.
float32 and float64 compile from this source: every accumulator starts from the arrays' own dtype
(``x.dtype.type(0.0)``), so a float32 call computes in float32. No fastmath.

Scratch: ``f``, ``b`` (n,) for the update; ``W`` (n, n + r), ``dw`` (n + r,), ``xt`` (n,) for the
time update. ``dq`` (r,) is the diagonal of the process noise in the coordinates of ``G`` (n, r).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def bierman_scalar_into(x, U, d, z, h, r, f, b):
    """x, U, d ← one scalar measurement z = h x + v, v ~ N(0, r); returns the innovation variance."""
    n = d.shape[0]
    zero = x.dtype.type(0.0)
    nu = z
    for i in range(n):
        nu -= h[i] * x[i]
    for j in range(n):
        s = zero
        for i in range(j + 1):
            s += U[i, j] * h[i]
        f[j] = s
        b[j] = d[j] * s
    alpha = x.dtype.type(r)
    for j in range(n):
        alpha_prev = alpha
        alpha = alpha_prev + f[j] * b[j]
        d[j] = d[j] * (alpha_prev / alpha)
        lam = -f[j] / alpha_prev
        for i in range(j):
            u_old = U[i, j]
            U[i, j] = u_old + b[i] * lam
            b[i] = b[i] + u_old * b[j]
    g = nu / alpha
    for i in range(n):
        x[i] += b[i] * g
    return alpha


@njit(cache=True)
def bierman_update_into(x, U, d, z, H, r_diag, f, b):
    """Rows of H one at a time (R diagonal, given as r_diag (m,)); whiten a full R before calling."""
    for j in range(z.shape[0]):
        bierman_scalar_into(x, U, d, z[j], H[j], r_diag[j], f, b)


@njit(cache=True)
def thornton_into(x, U, d, Phi, G, dq, W, dw, xt):
    """x ← Φ x and (U, d) ← the UD factors of Φ U D Uᵀ Φᵀ + G diag(dq) Gᵀ (modified weighted Gram–Schmidt)."""
    n = d.shape[0]
    r = dq.shape[0]
    zero = x.dtype.type(0.0)
    for i in range(n):
        for j in range(n):
            s = zero
            for k in range(j + 1):                    # U is unit upper triangular
                s += Phi[i, k] * U[k, j]
            W[i, j] = s
        for j in range(r):
            W[i, n + j] = G[i, j]
        s = zero
        for k in range(n):
            s += Phi[i, k] * x[k]
        xt[i] = s
    for i in range(n):
        x[i] = xt[i]
        dw[i] = d[i]
    for j in range(r):
        dw[n + j] = dq[j]
    for i in range(n):
        for j in range(n):
            U[i, j] = zero
        U[i, i] = x.dtype.type(1.0)
    for i in range(n - 1, -1, -1):
        s = zero
        for k in range(n + r):
            s += W[i, k] * W[i, k] * dw[k]
        d[i] = s
        for j in range(i):
            s = zero
            for k in range(n + r):
                s += W[j, k] * dw[k] * W[i, k]
            u = s / d[i]
            U[j, i] = u
            for k in range(n + r):
                W[j, k] -= u * W[i, k]
