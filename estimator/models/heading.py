"""Heading, 1-D. ``heading_model``: a heading value (true north, rad); ``mag_heading_model``: the
magnetic heading of a raw body-frame field sample, levelled inside the model (below).

``heading_model``: the yaw ψ of q_nb, ZYX convention, rad from north toward east.

    h(x) = ψ(q) = atan2(R₁₀, R₀₀),   y = wrap(z − ψ(q̂)) ∈ (−π, π]

z is a heading measured independently of the filter's attitude (dual-antenna GNSS, an external
compass, a simulator): do not feed it a heading levelled with the filter's own tilt, use
``mag_heading_model`` for that. Both models are usable by any filter: the attitude offsets come
from ``lay`` and no other block is touched, so ESKF layouts take them as they are.

Jacobian with the right error q = q̂ ⊗ Exp(δθ), R = R̂ (I + [δθ]×): column 0 of R̂[δθ]× is
(R̂ₖ₁ δθ₂ − R̂ₖ₂ δθ₁)ₖ, so with c = R₀₀² + R₁₀² = cos²θ
    ∂ψ/∂δθ = [0, R₁₀R₀₂ − R₀₀R₁₂, R₀₀R₁₁ − R₁₀R₀₁] / c = [0, R₂₁, R₂₂] / c
(the last step is R = cof(R) for a rotation). Heading is undefined at ±90° pitch: for
c < 1e-6 (|pitch| > 89.94°) the innovation is set to NaN, so the shared update rejects it with the
non-finite status bit and leaves the state untouched.
"""

import numpy as np
from numba import njit

from estimator.core.layout import BLK_ATT
from estimator.core.params import PRM_MAG_N
from estimator.core.so3 import quat_to_rot


@njit(cache=True)
def heading_model(x, lay, prm, z, y, Hc, hcols, R):
    ia, ea = lay[2 * BLK_ATT], lay[2 * BLK_ATT + 1]
    quat_to_rot(x[ia:ia + 4], R)
    c = R[0, 0] * R[0, 0] + R[1, 0] * R[1, 0]
    psi = np.arctan2(R[1, 0], R[0, 0])
    e = z[0] - psi
    y[0] = np.arctan2(np.sin(e), np.cos(e))
    if not (c >= x.dtype.type(1e-6)):
        y[0] = x.dtype.type(np.nan)
        c = x.dtype.type(1.0)
    for k in range(3):
        hcols[k] = ea + k
    Hc[0, 0] = x.dtype.type(0.0)
    Hc[0, 1] = (R[1, 0] * R[0, 2] - R[0, 0] * R[1, 2]) / c
    Hc[0, 2] = (R[0, 0] * R[1, 1] - R[1, 0] * R[0, 1]) / c
    return 1, 3


@njit(cache=True)
def mag_heading_model(x, lay, prm, z, y, Hc, hcols, R):
    """Magnetic heading from the raw body field z = m_b (gauss, 3 values), 1-D output.

    The heading a compass derives from m_b depends on the tilt it is levelled with. Levelling
    with the filter's own tilt and fusing the result through ``heading_model`` feeds the tilt
    error back as a heading "measurement" the Jacobian knows nothing about (a ×w_D/w_H gain
    loop; it diverges in a rotating, tilted body). Here the levelling is part of h instead:
    with w = R(q) m_b (the measured field rotated into NED by the estimate),

        h(q; m_b) = atan2(w_E, w_N) − dec,   dec = atan2(m_n,E, m_n,N),   measurement 0,
        y = wrap(dec − atan2(w_E, w_N))

    i.e. the angle that turns the levelled measured field onto the world-model declination (for
    a level vehicle, exactly ψ_mag − ψ̂). With q = q̂ ⊗ Exp(δθ), dw = −R̂ [m_b]× δθ and
    ∂atan2/∂w = g = [−w_E, w_N, 0]/(w_N² + w_E²), so ∂h/∂δθ = m_b × (R̂ᵀ g). A rotation about
    NED down moves h one for one; tilt moves it through the vertical field, as it does a compass.
    Undefined for a vertical field (w_N² + w_E² < 1e-6 gauss²): innovation NaN, rejected.
    """
    ia, ea = lay[2 * BLK_ATT], lay[2 * BLK_ATT + 1]
    quat_to_rot(x[ia:ia + 4], R)
    m0, m1, m2 = z[0], z[1], z[2]
    wn = R[0, 0] * m0 + R[0, 1] * m1 + R[0, 2] * m2
    we = R[1, 0] * m0 + R[1, 1] * m1 + R[1, 2] * m2
    rho2 = wn * wn + we * we
    dec = np.arctan2(prm[PRM_MAG_N + 1], prm[PRM_MAG_N])
    e = dec - np.arctan2(we, wn)
    y[0] = np.arctan2(np.sin(e), np.cos(e))
    if not (rho2 >= x.dtype.type(1e-6)):
        y[0] = x.dtype.type(np.nan)
        rho2 = x.dtype.type(1.0)
    g0 = -we / rho2
    g1 = wn / rho2
    # v = R̂ᵀ g (g has no down component)
    v0 = R[0, 0] * g0 + R[1, 0] * g1
    v1 = R[0, 1] * g0 + R[1, 1] * g1
    v2 = R[0, 2] * g0 + R[1, 2] * g1
    for k in range(3):
        hcols[k] = ea + k
    Hc[0, 0] = m1 * v2 - m2 * v1          # m_b × v
    Hc[0, 1] = m2 * v0 - m0 * v2
    Hc[0, 2] = m0 * v1 - m1 * v0
    return 1, 3
