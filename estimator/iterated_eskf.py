"""The iterated update for ESKF states: the ESKF's manifold and its own measurement models.

``solve_eskf`` runs iterated.py's Gauss-Newton / LM / Armijo loop on an ESKF nominal state of
any layout (offsets from ``lay``), with the measurement models of estimator/models/ (the same
code the ESKF fuses with, so an iterated ESKF and the plain one cannot drift apart):

    x ⊞ δ  = [q ⊗ Exp(δθ), every other error block added]      (storage-only blocks untouched)
    x ⊟ x0 = [Log(q0⁻¹ ⊗ q), differences],  A = blockdiag(J_r⁻¹(Log(q0⁻¹ ⊗ q)), I)

``EskfIterated`` owns the work arrays for one filter and fuses one measurement at a time into
(x, P) like ``eskf.fuse_direct`` (no gate, no variance floors: those stay the filter's job).
The posterior covariance is the inverse Gauss-Newton Hessian in the tangent space of the final
iterate, (I − KH) A⁻¹ P A⁻ᵀ, which to first order is the ESKF's reset G P⁺ Gᵀ (G = I − [½δθ]×).

Numba cache trap: the block dimensions below are module constants built from layout.py; after
changing layout.py run ``make clean-cache`` (CONVENTIONS.md).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .iterated import IT_EVAL, ST_ALPHA, ST_ITER, IteratedWork, it_advance, it_finish, it_start, make_opts
from .layout import BLK, BLK_ATT, BLOCK_SLOTS, CORE15, OPTIONAL
from .models.baro import baro_model
from .models.gnss_pos import gnss_pos_model
from .models.gnss_vel import gnss_vel_model
from .models.mag import mag_model
from .so3 import jr_inv, quat_exp_s, quat_log_s, quat_mul_s
from .status import MEAS, MEAS_BARO, MEAS_DIM, MEAS_GNSS_POS, MEAS_GNSS_VEL

_dims = [0] * len(BLOCK_SLOTS)
for _b in CORE15 + tuple(OPTIONAL.values()):
    _dims[BLK[_b.name]] = _b.ndx
BLOCK_NDX = tuple(_dims)            # tangent dimension per slot (0: storage only)
KINDS = ("gnss_pos", "gnss_vel", "baro", "mag")


@njit(cache=True)
def eskf_plus(x, dx, alpha, lay, out):
    for i in range(x.shape[0]):
        out[i] = x[i]
    for s in range(len(BLOCK_NDX)):
        ix, ie = lay[2 * s], lay[2 * s + 1]
        if ix < 0 or BLOCK_NDX[s] == 0:
            continue
        if s == BLK_ATT:
            dw, da, db, dc = quat_exp_s(x, alpha * dx[ie], alpha * dx[ie + 1], alpha * dx[ie + 2])
            w, a, b, c = quat_mul_s(x[ix], x[ix + 1], x[ix + 2], x[ix + 3], dw, da, db, dc)
            nq = np.sqrt(w * w + a * a + b * b + c * c)
            out[ix], out[ix + 1], out[ix + 2], out[ix + 3] = w / nq, a / nq, b / nq, c / nq
        else:
            for k in range(BLOCK_NDX[s]):
                out[ix + k] = x[ix + k] + alpha * dx[ie + k]


@njit(cache=True)
def eskf_minus(x, x0, lay, d, A):
    n = d.shape[0]
    for i in range(n):
        for j in range(n):
            A[i, j] = A.dtype.type(1.0) if i == j else A.dtype.type(0.0)
    for s in range(len(BLOCK_NDX)):
        ix, ie = lay[2 * s], lay[2 * s + 1]
        if ix < 0 or BLOCK_NDX[s] == 0:
            continue
        if s == BLK_ATT:
            w, a, b, c = quat_mul_s(x0[ix], -x0[ix + 1], -x0[ix + 2], -x0[ix + 3],
                                    x[ix], x[ix + 1], x[ix + 2], x[ix + 3])
            d[ie], d[ie + 1], d[ie + 2] = quat_log_s(x, w, a, b, c)
            jr_inv(x, d[ie], d[ie + 1], d[ie + 2], A[ie:ie + 3, ie:ie + 3])
        else:
            for k in range(BLOCK_NDX[s]):
                d[ie + k] = x[ix + k] - x0[ix + k]


@njit(cache=True)
def eskf_model(kind, x, lay, prm, z, r, H, y, Hc, hcols, Rw):
    """r = z − h(x) and the dense H (m×n) from the ESKF's model of ``kind``; returns m."""
    if kind == MEAS_GNSS_POS:
        m, nh = gnss_pos_model(x, lay, prm, z, y, Hc, hcols, Rw)
    elif kind == MEAS_GNSS_VEL:
        m, nh = gnss_vel_model(x, lay, prm, z, y, Hc, hcols, Rw)
    elif kind == MEAS_BARO:
        m, nh = baro_model(x, lay, prm, z, y, Hc, hcols, Rw)
    else:
        m, nh = mag_model(x, lay, prm, z, y, Hc, hcols, Rw)
    for i in range(m):
        r[i] = y[i]
        for j in range(H.shape[1]):
            H[i, j] = H.dtype.type(0.0)
        for c in range(nh):
            H[i, hcols[c]] = Hc[i, c]
    return m


@njit(cache=True)
def solve_eskf(kind, xbar, P, z, R, prm, lay, opts, x, Pout, Wnn, Wn, Wm, Wmn, LR, xt, st, cost, y, Hc, hcols, Rw):
    """Iterated update of one ESKF measurement (see iterated.py for the loop); returns an IT_* code."""
    code = it_start(xbar, P, R, opts, x, Wnn, Wn, LR, st, cost)
    while code == IT_EVAL:
        eskf_plus(x, Wn[2], st[ST_ALPHA], lay, xt)
        eskf_minus(xt, xbar, lay, Wn[3], Wnn[4])
        eskf_model(kind, xt, lay, prm, z, Wm[0], Wmn[0], y, Hc, hcols, Rw)
        code = it_advance(x, xt, opts, Wnn, Wn, Wm, Wmn, LR, st, cost)
    return it_finish(code, Pout, Wnn, Wn, st)


class EskfIterated:
    """Iterated updates for one ``Eskf`` (read-only use of its layout and parameters)."""

    def __init__(self, f, mode: int = 0, max_iter: int = 4, tol: float = 1e-9, **opts):
        self.f = f
        L = f.layout
        self.opts = make_opts(mode, max_iter, tol, **opts)
        self.work = {m: IteratedWork(L.nx, L.ndx, m, max_iter, f.dtype) for m in sorted(set(MEAS_DIM.values()))}
        self.x = np.zeros(L.nx, f.dtype)
        self.Pout = np.zeros((L.ndx, L.ndx), f.dtype)
        self.y = np.zeros(6, f.dtype)
        self.Hc = np.zeros((6, 12), f.dtype)
        self.hcols = np.zeros(12, np.int64)
        self.Rw = np.zeros((3, 3), f.dtype)

    def fuse(self, kind: str, z, var, x=None, P=None):
        """Iterated fusion of ``kind`` into (x, P) (default: the filter's f.x, f.P, written in place).

        Returns (IT_* code, iterations).
        """
        if kind not in KINDS:
            raise ValueError(f"no iterated model for {kind!r} (expected one of {', '.join(KINDS)})")
        f = self.f
        x = f.x if x is None else x
        P = f.P if P is None else P
        m = MEAS_DIM[kind]
        w = self.work[m]
        zz = np.ascontiguousarray(z, f.dtype).reshape(m)
        R = np.diag(np.asarray(var, f.dtype).reshape(m))
        code = solve_eskf(MEAS[kind], np.array(x, copy=True), np.array(P, copy=True), zz, R, f.prm, f.layout.lay,
                          self.opts, self.x, self.Pout, *w.args(), self.y, self.Hc, self.hcols, self.Rw)
        x[:] = self.x
        P[:] = self.Pout
        return int(code), int(w.st[ST_ITER])
