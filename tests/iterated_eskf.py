"""The iterated update for ESKF states (a dense reference, test code): the ESKF's manifold and its models.

Used by tests/test_iterated.py. The filter's own iterated update (``--filter iekf``) is
estimator/eskf/iterated_update.py; the retraction ``eskf_plus`` and the dense models ``eskf_model`` are
estimator/eskf/manifold.py (shared with the UKF-M).

``solve_eskf`` runs estimator/eskf/gauss_newton.py's Gauss-Newton / LM / Armijo loop on an ESKF nominal state of
any layout (offsets from ``lay``), with the measurement models of estimator/models/ (the same
code the ESKF fuses with, so an iterated ESKF and the plain one cannot drift apart):

    x ⊞ δ  = [q ⊗ Exp(δθ), every other error block added]      (storage-only blocks untouched)
    x ⊟ x0 = [Log(q0⁻¹ ⊗ q), differences],  A = blockdiag(J_r⁻¹(Log(q0⁻¹ ⊗ q)), I)

``EskfIterated`` owns the work arrays for one filter and fuses one measurement at a time into
(x, P) like ``eskf.fuse_direct`` (no gate, no variance floors: those stay the filter's job).
The posterior covariance is the inverse Gauss-Newton Hessian in the tangent space of the final
iterate, (I − KH) A⁻¹ P A⁻ᵀ, which to first order is the ESKF's reset G P⁺ Gᵀ (G = I − [½δθ]×).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from estimator.core.layout import BLK_ATT
from estimator.core.so3 import quat_log_s, quat_mul_s
from estimator.core.status import MEAS, MEAS_DIM
from estimator.eskf.gauss_newton import (
    IT_EVAL,
    ST_ALPHA,
    ST_ITER,
    IteratedWork,
    it_advance,
    it_finish,
    it_start,
    make_opts,
)
from estimator.eskf.manifold import BLOCK_NDX, eskf_model, eskf_plus
from tests.iterated_models import jr_inv

KINDS = ("gnss_pos", "gnss_vel", "baro", "mag")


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
