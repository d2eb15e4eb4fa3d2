"""Compiled rank-1 Cholesky update/downdate, the SR-UKF's primitive, over preallocated arrays.

``cholupdate_into(L, v, sign)`` overwrites the lower factor L (n, n) with that of L Lᵀ + sign · v vᵀ
(sign = +1 update, −1 downdate) and v with scratch values; it returns False, leaving L partly
updated, when a downdate pivot is ≤ 0 (the result would not be positive definite). Same algorithm
as ``srukf.cholupdate`` (which scales v by √|weight| first). ``@njit(cache=True)``, no fastmath,
float32 and float64 from this source: the arithmetic stays in L's dtype.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def cholupdate_into(L, v, sign):
    n = L.shape[0]
    sg = L.dtype.type(sign)
    for k in range(n):
        Lkk = L[k, k]
        r2 = Lkk * Lkk + sg * v[k] * v[k]
        if not r2 > 0.0:
            return False
        r = np.sqrt(r2)
        c = r / Lkk
        s = v[k] / Lkk
        L[k, k] = r
        for i in range(k + 1, n):
            L[i, k] = (L[i, k] + sg * s * v[i]) / c
            v[i] = c * v[i] - s * L[i, k]
    return True
