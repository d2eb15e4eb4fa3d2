"""Barometric height above the home origin (up positive), with an optional baro bias state.

h(x) = −p_d + b_baro ;  ∂h/∂δp_d = −1, ∂h/∂δb_baro = 1
"""

from numba import njit

from estimator.core.layout import BLK_BAROB, BLK_POS


@njit(cache=True)
def baro_model(x, lay, prm, z, y, Hc, hcols, R):
    ip, ib = lay[2 * BLK_POS], lay[2 * BLK_BAROB]
    ep, eb = lay[2 * BLK_POS + 1], lay[2 * BLK_BAROB + 1]
    h = -x[ip + 2]
    if ib >= 0:
        h += x[ib]
    y[0] = z[0] - h
    hcols[0] = ep + 2
    Hc[0, 0] = -x.dtype.type(1.0)
    if eb >= 0:
        hcols[1] = eb
        Hc[0, 1] = x.dtype.type(1.0)
        return 1, 2
    return 1, 1
