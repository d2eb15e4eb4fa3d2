"""SE₂(3) helpers for the InEKF (Numba, dtype-generic, allocation-free): exp, log, adjoints.

An element X = (R, v, p) of SE₂(3) is the 5×5 matrix [[R, v, p], [0, 1, 0], [0, 0, 1]]; its
tangent vector is ξ = (φ, ρ_v, ρ_p) (9), with the hat map
    ξ^ = [[φ×, ρ_v, ρ_p], [0, 0, 0], [0, 0, 0]].
Closed forms (Barfoot; Brossard et al.):
    Exp(ξ) = (Exp(φ), J_l(φ) ρ_v, J_l(φ) ρ_p),   Log(X) = (Log(R), J_l(φ)⁻¹ v, J_l(φ)⁻¹ p)
    J_l(φ) = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×²          (SO(3) left Jacobian)
    Ad_X   = [[R, 0, 0], [v× R, R, 0], [p× R, 0, R]]                  (Exp(Ad_X ξ) = X Exp(ξ) X⁻¹)
    ad_ξ   = [[φ×, 0, 0], [ρ_v×, φ×, 0], [ρ_p×, 0, φ×]]               ([ξ₁^, ξ₂^]^∨ = ad_ξ₁ ξ₂)
Every function writes into output arguments; constants come from the output's dtype so float32
callers stay float32. Quaternion helpers (Hamilton, [w, x, y, z]) are in so3.py.
"""

import numpy as np
from numba import njit

from estimator.core.so3 import quat_exp, quat_log, quat_to_rot


@njit(cache=True)
def _jl_coeffs(th2, T):
    """(a, b) with J_l = I + a[φ]× + b[φ]×²: a = (1 − cos θ)/θ², b = (θ − sin θ)/θ³ (series < 0.1 rad)."""
    if th2 < T(1e-2):
        a = T(0.5) - th2 * (T(1.0 / 24) - th2 * (T(1.0 / 720) - th2 * T(1.0 / 40320)))
        b = T(1.0 / 6) - th2 * (T(1.0 / 120) - th2 * (T(1.0 / 5040) - th2 * T(1.0 / 362880)))
    else:
        th = np.sqrt(th2)
        s = np.sin(T(0.5) * th)
        a = T(2.0) * s * s / th2
        b = (th - np.sin(th)) / (th2 * th)
    return a, b


@njit(cache=True)
def so3_left_jacobian(phi0, phi1, phi2, J):
    """J = J_l(φ), with Exp(φ + ε) ≈ Exp(J_l(φ) ε) Exp(φ)."""
    T = J.dtype.type
    one = T(1.0)
    th2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    a, b = _jl_coeffs(th2, T)
    # [φ]×² = φ φᵀ − θ² I
    J[0, 0] = one + b * (phi0 * phi0 - th2)
    J[1, 1] = one + b * (phi1 * phi1 - th2)
    J[2, 2] = one + b * (phi2 * phi2 - th2)
    J[0, 1] = -a * phi2 + b * phi0 * phi1
    J[1, 0] = a * phi2 + b * phi0 * phi1
    J[0, 2] = a * phi1 + b * phi0 * phi2
    J[2, 0] = -a * phi1 + b * phi0 * phi2
    J[1, 2] = -a * phi0 + b * phi1 * phi2
    J[2, 1] = a * phi0 + b * phi1 * phi2


@njit(cache=True)
def so3_left_jacobian_inv(phi0, phi1, phi2, J):
    """J = J_l(φ)⁻¹ = I − ½[φ]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [φ]×² (series below 0.1 rad)."""
    T = J.dtype.type
    one = T(1.0)
    th2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    if th2 < T(1e-2):
        c = T(1.0 / 12) + th2 * (T(1.0 / 720) + th2 * (T(1.0 / 30240) + th2 * T(1.0 / 1209600)))
    else:
        th = np.sqrt(th2)
        c = one / th2 - (one + np.cos(th)) / (T(2.0) * th * np.sin(th))
    h = T(0.5)
    J[0, 0] = one + c * (phi0 * phi0 - th2)
    J[1, 1] = one + c * (phi1 * phi1 - th2)
    J[2, 2] = one + c * (phi2 * phi2 - th2)
    J[0, 1] = h * phi2 + c * phi0 * phi1
    J[1, 0] = -h * phi2 + c * phi0 * phi1
    J[0, 2] = -h * phi1 + c * phi0 * phi2
    J[2, 0] = h * phi1 + c * phi0 * phi2
    J[1, 2] = h * phi0 + c * phi1 * phi2
    J[2, 1] = -h * phi0 + c * phi1 * phi2


@njit(cache=True)
def se23_exp(xi, R, v, p, J, q):
    """(R, v, p) = Exp(ξ) for ξ = (φ, ρ_v, ρ_p) (9). Scratch: J (3×3), q (4)."""
    quat_exp(xi[0], xi[1], xi[2], q)
    quat_to_rot(q, R)
    so3_left_jacobian(xi[0], xi[1], xi[2], J)
    for i in range(3):
        v[i] = J[i, 0] * xi[3] + J[i, 1] * xi[4] + J[i, 2] * xi[5]
        p[i] = J[i, 0] * xi[6] + J[i, 1] * xi[7] + J[i, 2] * xi[8]


@njit(cache=True)
def se23_log(q, v, p, xi, J):
    """ξ = Log(X) for X = (R(q), v, p); q a unit quaternion. Scratch: J (3×3)."""
    quat_log(q, xi[0:3])
    so3_left_jacobian_inv(xi[0], xi[1], xi[2], J)
    for i in range(3):
        xi[3 + i] = J[i, 0] * v[0] + J[i, 1] * v[1] + J[i, 2] * v[2]
        xi[6 + i] = J[i, 0] * p[0] + J[i, 1] * p[1] + J[i, 2] * p[2]


@njit(cache=True)
def se23_adjoint(R, v, p, Ad):
    """Ad (9×9) = Ad_X = [[R, 0, 0], [v×R, R, 0], [p×R, 0, R]]."""
    zero = Ad.dtype.type(0.0)
    for i in range(9):
        for j in range(9):
            Ad[i, j] = zero
    for b in range(3):
        for i in range(3):
            for j in range(3):
                Ad[3 * b + i, 3 * b + j] = R[i, j]
    for j in range(3):
        r0, r1, r2 = R[0, j], R[1, j], R[2, j]
        Ad[3, j] = v[1] * r2 - v[2] * r1
        Ad[4, j] = v[2] * r0 - v[0] * r2
        Ad[5, j] = v[0] * r1 - v[1] * r0
        Ad[6, j] = p[1] * r2 - p[2] * r1
        Ad[7, j] = p[2] * r0 - p[0] * r2
        Ad[8, j] = p[0] * r1 - p[1] * r0


@njit(cache=True)
def se23_ad(xi, ad):
    """ad (9×9) = ad_ξ = [[φ×, 0, 0], [ρ_v×, φ×, 0], [ρ_p×, 0, φ×]]."""
    zero = ad.dtype.type(0.0)
    for i in range(9):
        for j in range(9):
            ad[i, j] = zero
    for blk in range(4):
        # (row block, col block, vector offset): φ× on the diagonal, ρ× in the first column
        if blk < 3:
            r, c, o = 3 * blk, 3 * blk, 0
        else:
            r, c, o = 3, 0, 3
        a0, a1, a2 = xi[o], xi[o + 1], xi[o + 2]
        ad[r, c + 1] = -a2
        ad[r, c + 2] = a1
        ad[r + 1, c] = a2
        ad[r + 1, c + 2] = -a0
        ad[r + 2, c] = -a1
        ad[r + 2, c + 1] = a0
    a0, a1, a2 = xi[6], xi[7], xi[8]
    ad[6, 1] = -a2
    ad[6, 2] = a1
    ad[7, 0] = a2
    ad[7, 2] = -a0
    ad[8, 0] = -a1
    ad[8, 1] = a0


@njit(cache=True)
def se23_mul(Ra, va, pa, Rb, vb, pb, R, v, p):
    """(R, v, p) = X_a X_b = (R_a R_b, R_a v_b + v_a, R_a p_b + p_a). Outputs must not alias inputs."""
    for i in range(3):
        for j in range(3):
            R[i, j] = Ra[i, 0] * Rb[0, j] + Ra[i, 1] * Rb[1, j] + Ra[i, 2] * Rb[2, j]
        v[i] = Ra[i, 0] * vb[0] + Ra[i, 1] * vb[1] + Ra[i, 2] * vb[2] + va[i]
        p[i] = Ra[i, 0] * pb[0] + Ra[i, 1] * pb[1] + Ra[i, 2] * pb[2] + pa[i]


@njit(cache=True)
def se23_inv(Ra, va, pa, R, v, p):
    """(R, v, p) = X⁻¹ = (Rᵀ, −Rᵀ v, −Rᵀ p). Outputs must not alias inputs."""
    for i in range(3):
        for j in range(3):
            R[i, j] = Ra[j, i]
    for i in range(3):
        v[i] = -(Ra[0, i] * va[0] + Ra[1, i] * va[1] + Ra[2, i] * va[2])
        p[i] = -(Ra[0, i] * pa[0] + Ra[1, i] * pa[1] + Ra[2, i] * pa[2])
