"""GNSS position in tangent-plane NED with a body-frame lever arm and an optional GM bias.

h(x) = p_ned + R(q) l_b + b_gnss          (l_b: antenna position in body FRD, m)
∂h/∂δθ = −R [l_b]×,  ∂h/∂δp = I,  ∂h/∂δb_gnss = I
"""

from numba import njit

from estimator.core.layout import BLK_ATT, BLK_GNSSB, BLK_POS
from estimator.core.params import PRM_LEVER_X
from estimator.core.so3 import quat_to_rot


@njit(cache=True)
def gnss_pos_model(x, lay, prm, z, y, Hc, hcols, R):
    ia, ip, ib = lay[2 * BLK_ATT], lay[2 * BLK_POS], lay[2 * BLK_GNSSB]
    ea, ep, eb = lay[2 * BLK_ATT + 1], lay[2 * BLK_POS + 1], lay[2 * BLK_GNSSB + 1]
    quat_to_rot(x[ia:ia + 4], R)
    lx, ly, lz = prm[PRM_LEVER_X], prm[PRM_LEVER_X + 1], prm[PRM_LEVER_X + 2]
    zero = x.dtype.type(0.0)
    one = x.dtype.type(1.0)
    for i in range(3):
        h = x[ip + i] + R[i, 0] * lx + R[i, 1] * ly + R[i, 2] * lz
        if ib >= 0:
            h += x[ib + i]
        y[i] = z[i] - h
    nh = 0
    # attitude columns: −R [l]×  (column k = −R (e_k × l)... written out: −R·skew(l))
    for k in range(3):
        hcols[nh + k] = ea + k
    for i in range(3):
        # (R [l]×)[i,:] = [R_i1 lz − R_i2 ly, R_i2 lx − R_i0 lz, R_i0 ly − R_i1 lx]
        Hc[i, nh + 0] = -(R[i, 1] * lz - R[i, 2] * ly)
        Hc[i, nh + 1] = -(R[i, 2] * lx - R[i, 0] * lz)
        Hc[i, nh + 2] = -(R[i, 0] * ly - R[i, 1] * lx)
    nh += 3
    for k in range(3):
        hcols[nh + k] = ep + k
        for i in range(3):
            Hc[i, nh + k] = one if i == k else zero
    nh += 3
    if eb >= 0:
        for k in range(3):
            hcols[nh + k] = eb + k
            for i in range(3):
                Hc[i, nh + k] = one if i == k else zero
        nh += 3
    return 3, nh
