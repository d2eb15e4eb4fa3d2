"""GNSS velocity in tangent-plane NED, with the lever-arm rotation term.

h(x) = v_ned + R(q) (ω × l_b),  ω = ω_m − b_g (ω_m: the newest gyro sample)
∂h/∂δθ = −R [ω × l_b]×,  ∂h/∂δv = I,  ∂h/∂δb_g = R [l_b]×
"""

from numba import njit

from estimator.core.layout import BLK_ATT, BLK_BG, BLK_VEL
from estimator.core.params import PRM_GYRO_MEAS_X, PRM_LEVER_X
from estimator.core.so3 import quat_to_rot


@njit(cache=True)
def gnss_vel_model(x, lay, prm, z, y, Hc, hcols, R):
    ia, iv = lay[2 * BLK_ATT], lay[2 * BLK_VEL]
    ea, ev, eg = lay[2 * BLK_ATT + 1], lay[2 * BLK_VEL + 1], lay[2 * BLK_BG + 1]
    quat_to_rot(x[ia:ia + 4], R)
    lx, ly, lz = prm[PRM_LEVER_X], prm[PRM_LEVER_X + 1], prm[PRM_LEVER_X + 2]
    ig = lay[2 * BLK_BG]
    wx = prm[PRM_GYRO_MEAS_X] - x[ig]
    wy = prm[PRM_GYRO_MEAS_X + 1] - x[ig + 1]
    wz = prm[PRM_GYRO_MEAS_X + 2] - x[ig + 2]
    cx = wy * lz - wz * ly       # c = ω × l (body)
    cy = wz * lx - wx * lz
    cz = wx * ly - wy * lx
    zero = x.dtype.type(0.0)
    one = x.dtype.type(1.0)
    for i in range(3):
        y[i] = z[i] - (x[iv + i] + R[i, 0] * cx + R[i, 1] * cy + R[i, 2] * cz)
    for k in range(3):
        hcols[k] = ea + k
        hcols[3 + k] = ev + k
        hcols[6 + k] = eg + k
    for i in range(3):
        Hc[i, 0] = -(R[i, 1] * cz - R[i, 2] * cy)
        Hc[i, 1] = -(R[i, 2] * cx - R[i, 0] * cz)
        Hc[i, 2] = -(R[i, 0] * cy - R[i, 1] * cx)
        for k in range(3):
            Hc[i, 3 + k] = one if i == k else zero
        Hc[i, 6] = R[i, 1] * lz - R[i, 2] * ly
        Hc[i, 7] = R[i, 2] * lx - R[i, 0] * lz
        Hc[i, 8] = R[i, 0] * ly - R[i, 1] * lx
    return 3, 9
