"""Toy manifolds and measurement models for the iterated update (estimator/eskf/gauss_newton.py), each with its driver.

Test code only (tests/test_iterated.py, and ``jr_inv`` for tests/iterated_eskf.py, the dense
iterated ESKF). The filter's own iterated update (``--filter iekf``) is estimator/eskf/iterated_update.py;
the piece it shares with these toys, ``quat_log_s``, lives in estimator/core/so3.py.

Manifolds (``plus(x, dx, alpha, lay, out)``, ``minus(x, x0, lay, d, A)``):
  * ``rn``: ℝⁿ, ⊞ = +, ⊟ = −, A = I;
  * ``so3r``: x = [q_nb (4, [w,x,y,z]), e (k)], tangent [δθ (3, rad, body frame), δe (k)], right
    perturbation q = q̂ ⊗ Exp(δθ) as in the ESKF (CONVENTIONS.md). x ⊟ x0 = [Log(q0⁻¹ ⊗ q), e − e0]
    and A = blockdiag(J_r⁻¹(Log(q0⁻¹ ⊗ q)), I): the IKFoM correction Jacobian.
Models (``model(x, z, prm, r, H)``, r = z − h(x), H = ∂h(x ⊞ δ)/∂δ):
  * ``atan``: scalar h(x) = atan(x);
  * ``range_bearing``: x = p (2, m), sensor at prm[0:2]; h = [|p − s|, atan2(p_y − s_y, p_x − s_x)],
    the bearing residual wrapped to (−π, π];
  * ``vectors``: x = q_nb, h = [R(q)ᵀ v1, R(q)ᵀ v2] with v1 = prm[0:3], v2 = prm[3:6] (NED);
  * ``linear``: h(x) = H x with H = prm reshaped (m × n), for the cross-check against FilterPy.
"""

import numpy as np
from numba import njit

from estimator.core.so3 import quat_exp_s, quat_log_s, quat_mul_s, quat_rot_s
from estimator.eskf.gauss_newton import (
    IT_EVAL,
    ST_ACCEPTED,
    ST_ALPHA,
    ST_COST,
    ST_EVALS,
    ST_ITER,
    ST_LAMBDA,
    ST_LAST,
    ST_REJECTED,
    IteratedWork,
    it_advance,
    it_finish,
    it_start,
    make_opts,
)


# ------------------------------------------------------------------------ manifolds
@njit(cache=True)
def rn_plus(x, dx, alpha, lay, out):
    for i in range(x.shape[0]):
        out[i] = x[i] + alpha * dx[i]


@njit(cache=True)
def rn_minus(x, x0, lay, d, A):
    n = d.shape[0]
    for i in range(n):
        d[i] = x[i] - x0[i]
        for j in range(n):
            A[i, j] = A.dtype.type(1.0) if i == j else A.dtype.type(0.0)


@njit(cache=True)
def jr_inv(like, p0, p1, p2, A):
    """A[:3,:3] = J_r⁻¹(φ) = I + ½[φ]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [φ]×²."""
    dt = like.dtype.type
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    if th2 < dt(1e-8):
        c = dt(1.0 / 12.0) + th2 * dt(1.0 / 720.0)
    else:
        th = np.sqrt(th2)
        c = dt(1.0) / th2 - (dt(1.0) + np.cos(th)) / (dt(2.0) * th * np.sin(th))
    # [φ]×² = φφᵀ − θ² I
    S = ((dt(0.0), -p2, p1), (p2, dt(0.0), -p0), (-p1, p0, dt(0.0)))
    ph = (p0, p1, p2)
    for i in range(3):
        for j in range(3):
            s2 = ph[i] * ph[j] - (th2 if i == j else dt(0.0))
            A[i, j] = (dt(1.0) if i == j else dt(0.0)) + dt(0.5) * S[i][j] + c * s2


@njit(cache=True)
def so3r_plus(x, dx, alpha, lay, out):
    qw, qx, qy, qz = quat_exp_s(x, alpha * dx[0], alpha * dx[1], alpha * dx[2])
    w, a, b, c = quat_mul_s(x[0], x[1], x[2], x[3], qw, qx, qy, qz)
    nq = np.sqrt(w * w + a * a + b * b + c * c)
    out[0], out[1], out[2], out[3] = w / nq, a / nq, b / nq, c / nq
    for i in range(4, x.shape[0]):
        out[i] = x[i] + alpha * dx[i - 1]


@njit(cache=True)
def so3r_minus(x, x0, lay, d, A):
    n = d.shape[0]
    w, a, b, c = quat_mul_s(x0[0], -x0[1], -x0[2], -x0[3], x[0], x[1], x[2], x[3])
    d[0], d[1], d[2] = quat_log_s(x, w, a, b, c)
    for i in range(n):
        for j in range(n):
            A[i, j] = A.dtype.type(1.0) if i == j else A.dtype.type(0.0)
    jr_inv(x, d[0], d[1], d[2], A)
    for i in range(3, n):
        d[i] = x[i + 1] - x0[i + 1]


# ------------------------------------------------------------------------ models
@njit(cache=True)
def atan_model(x, z, prm, r, H):
    r[0] = z[0] - np.arctan(x[0])
    H[0, 0] = x.dtype.type(1.0) / (x.dtype.type(1.0) + x[0] * x[0])


@njit(cache=True)
def range_bearing_model(x, z, prm, r, H):
    dx = x[0] - prm[0]
    dy = x[1] - prm[1]
    rho2 = dx * dx + dy * dy
    rho = np.sqrt(rho2)
    r[0] = z[0] - rho
    e = z[1] - np.arctan2(dy, dx)
    pi = x.dtype.type(np.pi)
    r[1] = e - x.dtype.type(2.0) * pi * np.floor((e + pi) / (x.dtype.type(2.0) * pi))
    H[0, 0] = dx / rho
    H[0, 1] = dy / rho
    H[1, 0] = -dy / rho2
    H[1, 1] = dx / rho2


@njit(cache=True)
def vectors_model(x, z, prm, r, H):
    R = quat_rot_s(x, x[0], x[1], x[2], x[3])
    for k in range(2):
        v0, v1, v2 = prm[3 * k], prm[3 * k + 1], prm[3 * k + 2]
        b0 = R[0] * v0 + R[3] * v1 + R[6] * v2        # Rᵀ v
        b1 = R[1] * v0 + R[4] * v1 + R[7] * v2
        b2 = R[2] * v0 + R[5] * v1 + R[8] * v2
        o = 3 * k
        r[o], r[o + 1], r[o + 2] = z[o] - b0, z[o + 1] - b1, z[o + 2] - b2
        # R(q Exp δ)ᵀ v ≈ Rᵀv − [δ]× Rᵀv = Rᵀv + [Rᵀv]× δ
        H[o, 0], H[o, 1], H[o, 2] = 0.0, -b2, b1
        H[o + 1, 0], H[o + 1, 1], H[o + 1, 2] = b2, 0.0, -b0
        H[o + 2, 0], H[o + 2, 1], H[o + 2, 2] = -b1, b0, 0.0


@njit(cache=True)
def linear_model(x, z, prm, r, H):
    m, n = H.shape
    for i in range(m):
        s = x.dtype.type(0.0)
        for j in range(n):
            H[i, j] = prm[i * n + j]
            s += H[i, j] * x[j]
        r[i] = z[i] - s


# ------------------------------------------------------------------------ drivers (see iterated.py)
@njit(cache=True)
def solve_atan(xbar, P, z, R, prm, lay, opts, x, Pout, Wnn, Wn, Wm, Wmn, LR, xt, st, cost):
    code = it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost)
    while code == IT_EVAL:
        rn_plus(x, Wn[2], st[ST_ALPHA], lay, xt)
        rn_minus(xt, xbar, lay, Wn[3], Wnn[4])
        atan_model(xt, z, prm, Wm[0], Wmn[0])
        code = it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost)
    return it_finish(code, Pout, Wnn, Wn, st)


@njit(cache=True)
def solve_range_bearing(xbar, P, z, R, prm, lay, opts, x, Pout, Wnn, Wn, Wm, Wmn, LR, xt, st, cost):
    code = it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost)
    while code == IT_EVAL:
        rn_plus(x, Wn[2], st[ST_ALPHA], lay, xt)
        rn_minus(xt, xbar, lay, Wn[3], Wnn[4])
        range_bearing_model(xt, z, prm, Wm[0], Wmn[0])
        code = it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost)
    return it_finish(code, Pout, Wnn, Wn, st)


@njit(cache=True)
def solve_vectors(xbar, P, z, R, prm, lay, opts, x, Pout, Wnn, Wn, Wm, Wmn, LR, xt, st, cost):
    code = it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost)
    while code == IT_EVAL:
        so3r_plus(x, Wn[2], st[ST_ALPHA], lay, xt)
        so3r_minus(xt, xbar, lay, Wn[3], Wnn[4])
        vectors_model(xt, z, prm, Wm[0], Wmn[0])
        code = it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost)
    return it_finish(code, Pout, Wnn, Wn, st)


@njit(cache=True)
def solve_linear(xbar, P, z, R, prm, lay, opts, x, Pout, Wnn, Wn, Wm, Wmn, LR, xt, st, cost):
    code = it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost)
    while code == IT_EVAL:
        rn_plus(x, Wn[2], st[ST_ALPHA], lay, xt)
        rn_minus(xt, xbar, lay, Wn[3], Wnn[4])
        linear_model(xt, z, prm, Wm[0], Wmn[0])
        code = it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost)
    return it_finish(code, Pout, Wnn, Wn, st)


SOLVERS = {"atan": (solve_atan, 1), "range_bearing": (solve_range_bearing, 2),
           "vectors": (solve_vectors, 3), "linear": (solve_linear, None)}
_NO_LAY = np.full(1, -1, np.int64)


def map_update(model: str, xbar, P, z, R, prm=None, mode: int = 0, max_iter: int = 4, tol: float = 1e-10,
               shift: bool = True, use_jac: bool = True, lm_tau: float = 1e-3, c1: float = 1e-4,
               max_halvings: int = 30):
    """Run one iterated update of a named model; returns (x, P⁺, code, info dict, accepted costs).

    Convenience for tests and reports (allocates its work arrays); a filter keeps one
    ``IteratedWork`` and calls the ``solve_*`` wrapper directly.
    """
    solver, _n = SOLVERS[model]
    xbar = np.ascontiguousarray(xbar, np.float64)
    P = np.ascontiguousarray(np.atleast_2d(P), np.float64)
    z = np.ascontiguousarray(np.atleast_1d(z), np.float64)
    R = np.ascontiguousarray(np.atleast_2d(R), np.float64)
    prm = np.zeros(1) if prm is None else np.ascontiguousarray(prm, np.float64)
    n, m = P.shape[0], z.shape[0]
    w = IteratedWork(xbar.shape[0], n, m, max_iter)
    x = np.zeros_like(xbar)
    Pout = np.zeros((n, n))
    opts = make_opts(mode, max_iter, tol, shift, use_jac, lm_tau, c1, max_halvings)
    code = solver(xbar, P, z, R, prm, _NO_LAY, opts, x, Pout, *w.args())
    st = w.st
    info = {"iterations": int(st[ST_ITER]), "accepted": int(st[ST_ACCEPTED]), "evaluations": int(st[ST_EVALS]),
            "cost": float(st[ST_COST]), "last_step": float(st[ST_LAST]), "lambda": float(st[ST_LAMBDA]),
            "rejected": int(st[ST_REJECTED])}
    return x, Pout, int(code), info, w.cost[np.isfinite(w.cost)]
