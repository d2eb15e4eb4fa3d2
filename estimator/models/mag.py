"""3-D magnetometer in body FRD (gauss) with an optional hard-iron state.

h(x) = R(q)ᵀ m_ned + b_mag          (m_ned: Earth field from the firmware's world model)
With q = q̂ ⊗ Exp(δθ): R(q)ᵀ ≈ (I − [δθ]×) R̂ᵀ, so ∂h/∂δθ = [R̂ᵀ m_ned]×, ∂h/∂δb_mag = I.
"""

from numba import njit

from estimator.core.layout import BLK_ATT, BLK_MAGB
from estimator.core.params import PRM_MAG_N
from estimator.core.so3 import quat_to_rot


@njit(cache=True)
def mag_model(x, lay, prm, z, y, Hc, hcols, R):
    ia, ib = lay[2 * BLK_ATT], lay[2 * BLK_MAGB]
    ea, eb = lay[2 * BLK_ATT + 1], lay[2 * BLK_MAGB + 1]
    quat_to_rot(x[ia:ia + 4], R)
    mn0, mn1, mn2 = prm[PRM_MAG_N], prm[PRM_MAG_N + 1], prm[PRM_MAG_N + 2]
    # m_b = Rᵀ m_n
    mb0 = R[0, 0] * mn0 + R[1, 0] * mn1 + R[2, 0] * mn2
    mb1 = R[0, 1] * mn0 + R[1, 1] * mn1 + R[2, 1] * mn2
    mb2 = R[0, 2] * mn0 + R[1, 2] * mn1 + R[2, 2] * mn2
    y[0] = z[0] - mb0
    y[1] = z[1] - mb1
    y[2] = z[2] - mb2
    if ib >= 0:
        y[0] -= x[ib]
        y[1] -= x[ib + 1]
        y[2] -= x[ib + 2]
    zero = x.dtype.type(0.0)
    one = x.dtype.type(1.0)
    for k in range(3):
        hcols[k] = ea + k
    # [m_b]×
    Hc[0, 0] = zero
    Hc[0, 1] = -mb2
    Hc[0, 2] = mb1
    Hc[1, 0] = mb2
    Hc[1, 1] = zero
    Hc[1, 2] = -mb0
    Hc[2, 0] = -mb1
    Hc[2, 1] = mb0
    Hc[2, 2] = zero
    if ib >= 0:
        for k in range(3):
            hcols[3 + k] = eb + k
            for i in range(3):
                Hc[i, 3 + k] = one if i == k else zero
        return 3, 6
    return 3, 3
