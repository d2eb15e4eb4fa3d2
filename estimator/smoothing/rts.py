"""Rauch-Tung-Striebel smoothing: linear, and on the manifold for ESKF histories.

Indexing: record k holds the filtered estimate
(x_f[k], P_f[k]) after every update at t_k, and the prediction *into* t_k from t_{k−1}:
(x_p[k], P_p[k]) with its transition Φ[k] (Φ[0], x_p[0], P_p[0] are unused). Backward pass,
k = N−2 … 0::

    C_k    = P_f[k] Φ[k+1]ᵀ P_p[k+1]⁻¹        (Cholesky solve of P_p[k+1]; never an inverse)
    δ      = x_s[k+1] ⊟ x_p[k+1]
    x_s[k] = x_f[k] ⊞ C_k δ
    P_s[k] = P_f[k] + C_k (P_s[k+1] − P_p[k+1]) C_kᵀ      (symmetrised)

On ℝⁿ, ⊞/⊟ are + and −. For the ESKF (right, body-frame attitude error, CONVENTIONS.md),
x ⊟ x0 = [Log(q0⁻¹ ⊗ q), v − v0, p − p0, biases − biases0] and x ⊞ δ = [q ⊗ Exp(δθ), v + δv, …].
First-order approximation, as in every ESKF smoother: P_s[k+1] lives in the tangent space at
x_s[k+1] and P_p[k+1] in the one at x_p[k+1]; their difference is used without the (second
order) Jacobian of that change of point.

Post-flight only (NumPy/SciPy, not compiled): 6000 records of 22 states take ~0.2 s.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from estimator.core.layout import StateLayout
from estimator.smoothing.consistency import error_state


def rts_backward(x_f, P_f, x_p, P_p, Phi, plus=None, minus=None):
    """Smoothed (x_s, P_s, C) from a forward history; ``plus``/``minus`` default to ℝⁿ.

    Shapes: x_f, x_p (N, nx); P_f, P_p, Phi (N, n, n). ``plus(x, dx) -> x'`` and
    ``minus(x, x0) -> dx`` act on single states. C (N−1, n, n) holds the smoother gains.
    """
    x_f = np.asarray(x_f, np.float64)
    P_f = np.asarray(P_f, np.float64)
    N = x_f.shape[0]
    n = P_f.shape[1]
    x_s = x_f.copy()
    P_s = P_f.copy()
    C = np.zeros((max(N - 1, 0), n, n))
    for k in range(N - 2, -1, -1):
        fac = cho_factor(P_p[k + 1])
        C[k] = cho_solve(fac, Phi[k + 1] @ P_f[k]).T     # C = P_f Φᵀ P_p⁻¹, as (P_p⁻¹ Φ P_f)ᵀ
        delta = x_s[k + 1] - x_p[k + 1] if minus is None else minus(x_s[k + 1], x_p[k + 1])
        corr = C[k] @ delta
        x_s[k] = x_f[k] + corr if plus is None else plus(x_f[k], corr)
        Pk = P_f[k] + C[k] @ (P_s[k + 1] - P_p[k + 1]) @ C[k].T
        P_s[k] = 0.5 * (Pk + Pk.T)
    return x_s, P_s, C


def rts_linear(x_f, P_f, F, Q):
    """Linear RTS with FilterPy's ``rts_smoother(Xs, Ps, Fs, Qs)`` convention: F[k], Q[k] map k → k+1.

    F and Q may also be single (n, n) matrices. Returns (x_s, P_s, C).
    """
    x_f = np.asarray(x_f, np.float64)
    P_f = np.asarray(P_f, np.float64)
    N, n = x_f.shape
    F = np.broadcast_to(F, (N, n, n))
    Q = np.broadcast_to(Q, (N, n, n))
    x_p = np.zeros_like(x_f)
    P_p = np.zeros_like(P_f)
    Phi = np.zeros_like(P_f)
    for k in range(N - 1):
        Phi[k + 1] = F[k]
        x_p[k + 1] = F[k] @ x_f[k]
        P_p[k + 1] = F[k] @ P_f[k] @ F[k].T + Q[k]
    return rts_backward(x_f, P_f, x_p, P_p, Phi)


# ---------------------------------------------------------------- ESKF manifold operations
def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def quat_exp(phi):
    """Exp of a rotation vector (rad) as [w, x, y, z]."""
    th = float(np.linalg.norm(phi))
    if th < 1e-12:
        return np.array([1.0, 0.5 * phi[0], 0.5 * phi[1], 0.5 * phi[2]])
    s = np.sin(0.5 * th) / th
    return np.array([np.cos(0.5 * th), s * phi[0], s * phi[1], s * phi[2]])


def eskf_plus(layout: StateLayout, x, dx):
    """x ⊞ δx for a nominal ESKF state (nx,): q ⊗ Exp(δθ), other error blocks added, storage-only kept."""
    out = np.array(x, np.float64, copy=True)
    for b in layout.blocks:
        if not b.ndx:
            continue
        sx, sd = layout.x[b.name], layout.dx[b.name]
        if b.name == "att":
            q = _quat_mul(out[sx], quat_exp(dx[sd]))
            out[sx] = q / np.linalg.norm(q)
        else:
            out[sx] = out[sx] + dx[sd]
    return out


def eskf_minus(layout: StateLayout, x, x0):
    """x ⊟ x0 = [Log(q0⁻¹ ⊗ q), differences] (ndx,), the ESKF's right body-frame error."""
    return error_state(layout, np.asarray(x0)[None], np.asarray(x)[None])[0]


def rts_eskf(layout: StateLayout, x_f, P_f, x_p, P_p, Phi):
    """Manifold RTS of an ESKF history (see history.py for what the filter must log)."""
    return rts_backward(x_f, P_f, x_p, P_p, Phi,
                        plus=lambda x, d: eskf_plus(layout, x, d), minus=lambda x, x0: eskf_minus(layout, x, x0))
