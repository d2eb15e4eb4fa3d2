"""Accelerometer tilt for the MEKF: the predicted specific force in body FRD (m/s²).

    h(x) = R(q)ᵀ (a_n − g_n) + (ω_m − b_g) × v_b [+ b_a]

Accelerometers measure f_b = R_nbᵀ (a_n − g_n) (CONVENTIONS.md), so with the vehicle's kinematic
acceleration a_n known the accelerometer is an unbiased tilt reference. a_n comes from one of two
sources, written by the MEKF kernel into the prm slots ``grav_a_n`` / ``grav_v_b`` before each call
(both zero means the plain ``a_n = 0`` tilt model, about [0, 0, −g] in level flight):

* ``grav_a_n``: an NED acceleration estimate from the caller (e.g. GNSS velocity differences);
* ``grav_v_b``: a body-frame velocity (e.g. true airspeed along body x). In a steady turn
  v̇_b ≈ 0, so a_b = v̇_b + ω × v_b ≈ ω × v_b, i.e. a_n ≈ R(q)(ω × v_b); then R(q)ᵀ a_n = ω × v_b
  with ω = ω_m − b_g, ω_m the window-mean raw gyro (prm ``gyro_meas``).

Jacobians with the right error q = q̂ ⊗ Exp(δθ), R(q)ᵀ ≈ (I − [δθ]×) R̂ᵀ, u = R̂ᵀ(a_n − g_n):
    ∂h/∂δθ = [u]×          ∂h/∂δb_g = [v_b]×   (ω × v = −[v]× ω, ω = ω_m − b_g)
The bias columns are emitted only when v_b ≠ 0 (and the layout holds a gyro bias). A layout with
an accelerometer-bias block (the MEKF's ``accel_bias`` option) adds b_a, ∂h/∂δb_a = I: a constant
accelerometer bias is otherwise read as tilt, b_a/g rad (20 mg ≈ 1.1°), whatever the rest of the
model gets right. It is observable against a kinematic acceleration once the heading changes.

A coordinated turn is why the kinematic term matters: there the specific force stays along body
z, so the plain model (a_n = 0) pulls the estimate toward wings-level. The MEKF also gates the
update on |‖f_m‖ − ‖h(x̂)‖| (PX4 ``attitude_estimator_q``'s norm test), see mekf/kernels.py.
"""

from numba import njit

from estimator.core.layout import BLK_ATT, BLK_BA, BLK_BG
from estimator.core.params import MPRM_GRAV_A_N, MPRM_GRAV_V_B, PRM_GRAVITY, PRM_GYRO_MEAS_X
from estimator.core.so3 import quat_to_rot


@njit(cache=True)
def gravity_model(x, lay, prm, z, y, Hc, hcols, R):
    ia, ig = lay[2 * BLK_ATT], lay[2 * BLK_BG]
    ea, eg = lay[2 * BLK_ATT + 1], lay[2 * BLK_BG + 1]
    quat_to_rot(x[ia:ia + 4], R)
    d0 = prm[MPRM_GRAV_A_N]
    d1 = prm[MPRM_GRAV_A_N + 1]
    d2 = prm[MPRM_GRAV_A_N + 2] - prm[PRM_GRAVITY]     # a_n − g_n
    # u = Rᵀ (a_n − g_n)
    u0 = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
    u1 = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
    u2 = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
    zero = x.dtype.type(0.0)
    for k in range(3):
        hcols[k] = ea + k
    Hc[0, 0] = zero
    Hc[0, 1] = -u2
    Hc[0, 2] = u1
    Hc[1, 0] = u2
    Hc[1, 1] = zero
    Hc[1, 2] = -u0
    Hc[2, 0] = -u1
    Hc[2, 1] = u0
    Hc[2, 2] = zero
    v0, v1, v2 = prm[MPRM_GRAV_V_B], prm[MPRM_GRAV_V_B + 1], prm[MPRM_GRAV_V_B + 2]
    nh = 3
    if ig >= 0 and (v0 != zero or v1 != zero or v2 != zero):
        w0 = prm[PRM_GYRO_MEAS_X] - x[ig]
        w1 = prm[PRM_GYRO_MEAS_X + 1] - x[ig + 1]
        w2 = prm[PRM_GYRO_MEAS_X + 2] - x[ig + 2]
        u0 += w1 * v2 - w2 * v1            # + ω × v_b
        u1 += w2 * v0 - w0 * v2
        u2 += w0 * v1 - w1 * v0
        for k in range(3):
            hcols[3 + k] = eg + k
        Hc[0, 3] = zero                    # [v_b]×
        Hc[0, 4] = -v2
        Hc[0, 5] = v1
        Hc[1, 3] = v2
        Hc[1, 4] = zero
        Hc[1, 5] = -v0
        Hc[2, 3] = -v1
        Hc[2, 4] = v0
        Hc[2, 5] = zero
        nh = 6
    iba, eba = lay[2 * BLK_BA], lay[2 * BLK_BA + 1]
    if iba >= 0:                           # + b_a (optional accelerometer-bias block)
        u0 += x[iba]
        u1 += x[iba + 1]
        u2 += x[iba + 2]
        one = x.dtype.type(1.0)
        for k in range(3):
            hcols[nh + k] = eba + k
            for i in range(3):
                Hc[i, nh + k] = one if i == k else zero
        nh += 3
    y[0] = z[0] - u0
    y[1] = z[1] - u1
    y[2] = z[2] - u2
    return 3, nh
