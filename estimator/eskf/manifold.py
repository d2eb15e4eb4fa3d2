"""The ESKF's manifold retraction and its measurement models in dense form, for the sigma-point filter.

Used by the UKF on the manifold (estimator/ukfm/kernels.py), which runs on an ESKF layout of any
size (offsets from ``lay``):

    x ⊞ δ  = [q ⊗ Exp(δθ), every other error block added]      (storage-only blocks untouched)

with the right, body-frame attitude error of the ESKF (CONVENTIONS.md). ``eskf_model`` gives the
residual ``r = z − h(x)`` and the dense Jacobian ``H`` (m × ndx) of the ESKF's own models
(estimator/models/), so a filter built on them cannot drift apart from the ESKF's fusion.
(The inverse retraction is ``ukfm.kernels._local`` in the kernels and ``rts.eskf_minus`` in Python.)

Numba cache trap: the block dimensions below are module constants built from layout.py; after
changing layout.py run ``make clean-cache`` (CONVENTIONS.md).
"""

import numpy as np
from numba import njit

from estimator.core.layout import BLK, BLK_ATT, BLOCK_SLOTS, CORE15, OPTIONAL
from estimator.core.so3 import quat_exp_s, quat_mul_s
from estimator.core.status import MEAS_BARO, MEAS_GNSS_POS, MEAS_GNSS_VEL
from estimator.models.baro import baro_model
from estimator.models.gnss_pos import gnss_pos_model
from estimator.models.gnss_vel import gnss_vel_model
from estimator.models.mag import mag_model

_dims = [0] * len(BLOCK_SLOTS)
for _b in CORE15 + tuple(OPTIONAL.values()):
    _dims[BLK[_b.name]] = _b.ndx
BLOCK_NDX = tuple(_dims)            # tangent dimension per slot (0: storage only)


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
