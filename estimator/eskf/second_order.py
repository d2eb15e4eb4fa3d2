"""Second-order mean correction of the ESKF propagation (optional; the prediction's E[δx] ≠ 0 terms).

A first-order filter propagates the nominal state with the error's mean taken as zero. With the
right, body-frame errors of this filter (CONVENTIONS.md: R = R̂ Exp(δθ), b = b̂ + δb), the
second-order expansion of the true dynamics has non-zero means that it drops:

velocity, from ``R Exp(δθ)(f̂ − δb_a)`` with ``Exp(δθ) ≈ I + [δθ]× + ½[δθ]×²``:

    E[v̇] − v̇̂ = R̂ ( ½ (P_θθ − tr(P_θθ) I) f̂ − c_a ),    c_a = E[δθ × δb_a]

(the first term is the "1 − cos" term: E[½[δθ]×²] = ½(P_θθ − tr P_θθ I));

attitude, from ``J_r(δθ) δθ̇ = −δb_g + [δθ]× ω̂ − ½[δθ]×² ω̂`` with ``J_r⁻¹ ≈ I + ½[δθ]×``
(the ω̂ terms cancel at second order):

    E[δθ̇] = −½ c_g,    c_g = E[δθ × δb_g].

Both are moved into the nominal state over each covariance-prediction interval (P at the start of
the interval): ``v̂ += Δv``, ``q̂ ← q̂ ⊗ Exp(φ)``. ``(c)_i = Σ ε_ijk P[θ_j, b_k]``, read from the
cross-covariance block; no state means change if the attitude error is uncorrelated with the biases.

Effect on the default ESKF, 30 seeds of ``cruise``, 10 Hz epochs in 5–60 s (ANEES value and the
share of epochs inside the two-sided 95 % bounds), measured with the GNSS bias mean decay on:

    first order     9dof 9.42 (98.0 %)   core15 14.92 (86.3 %)   full 21.83 (80.7 %)
    second order    9dof 9.51 (98.9 %)   core15 15.04 (87.8 %)   full 21.92 (82.3 %)

so ``EskfConfig.second_order`` defaults to on. The epochs outside are in the first ~10 s after
alignment, while the attitude and bias errors are largest.
"""

from __future__ import annotations

from numba import njit

from estimator.core.layout import BLK_ATT, BLK_BA, BLK_BG
from estimator.core.so3 import quat_rot_s


@njit(cache=True)
def _cross_cov(P, it, ib):
    """E[δθ × δb] from the cross-covariance P[θ, b]: (P₁₂ − P₂₁, P₂₀ − P₀₂, P₀₁ − P₁₀) with P_jk = P[θ_j, b_k]."""
    c0 = P[it + 1, ib + 2] - P[it + 2, ib + 1]
    c1 = P[it + 2, ib] - P[it, ib + 2]
    c2 = P[it, ib + 1] - P[it + 1, ib]
    return c0, c1, c2


@njit(cache=True)
def second_order_means(x, P, lay, f0, f1, f2, dt):
    """(Δv_ned (3), φ_body (3)) over an interval of length dt with bias-corrected mean force f̂ (body).

    Returns the velocity increment and the attitude correction to apply to the nominal state.
    Blocks absent from the layout (no accel or gyro bias) contribute nothing.
    """
    z = x.dtype.type(0.0)
    half = x.dtype.type(0.5)
    it = lay[2 * BLK_ATT + 1]
    ia = lay[2 * BLK_ATT]
    # ½ (P_θθ − tr I) f̂
    tr = P[it, it] + P[it + 1, it + 1] + P[it + 2, it + 2]
    s0 = half * (P[it, it] * f0 + P[it, it + 1] * f1 + P[it, it + 2] * f2 - tr * f0)
    s1 = half * (P[it + 1, it] * f0 + P[it + 1, it + 1] * f1 + P[it + 1, it + 2] * f2 - tr * f1)
    s2 = half * (P[it + 2, it] * f0 + P[it + 2, it + 1] * f1 + P[it + 2, it + 2] * f2 - tr * f2)
    iba = lay[2 * BLK_BA + 1]
    if iba >= 0:
        ca0, ca1, ca2 = _cross_cov(P, it, iba)
        s0 -= ca0
        s1 -= ca1
        s2 -= ca2
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = quat_rot_s(x, x[ia], x[ia + 1], x[ia + 2], x[ia + 3])
    dv0 = (r00 * s0 + r01 * s1 + r02 * s2) * dt
    dv1 = (r10 * s0 + r11 * s1 + r12 * s2) * dt
    dv2 = (r20 * s0 + r21 * s1 + r22 * s2) * dt
    ibg = lay[2 * BLK_BG + 1]
    p0 = p1 = p2 = z
    if ibg >= 0:
        cg0, cg1, cg2 = _cross_cov(P, it, ibg)
        p0, p1, p2 = -half * cg0 * dt, -half * cg1 * dt, -half * cg2 * dt
    return dv0, dv1, dv2, p0, p1, p2
