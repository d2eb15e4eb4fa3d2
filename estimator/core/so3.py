"""Quaternion and SO(3) helpers for the kernels (Numba, dtype-generic, allocation-free).

Conventions (CONVENTIONS.md): Hamilton product, storage ``[w, x, y, z]``, ``q_nb`` rotates body
vectors into NED: ``v_n = R(q_nb) v_b``. ``Exp``/``Log`` map rotation vectors (rad) to unit
quaternions and back. Every function writes into an output argument so no kernel allocates.
Constants are built from the argument's dtype so float32 kernels stay float32.
"""

import numpy as np
from numba import njit


@njit(cache=True)
def quat_mul(a, b, out):
    """out = a ⊗ b (Hamilton). ``out`` must not alias ``a`` or ``b``."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw


@njit(cache=True)
def quat_exp(phi0, phi1, phi2, out):
    """out = Exp(φ): the unit quaternion of rotation vector φ (rad). Series near zero."""
    one = out.dtype.type(1.0)
    half = out.dtype.type(0.5)
    th2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    if th2 < out.dtype.type(1e-8):
        # sin(θ/2)/θ ≈ 1/2 - θ²/48 ; cos(θ/2) ≈ 1 - θ²/8, exact to rounding at these angles
        s = half - th2 * out.dtype.type(1.0 / 48.0)
        c = one - th2 * out.dtype.type(0.125)
    else:
        th = np.sqrt(th2)
        s = np.sin(half * th) / th
        c = np.cos(half * th)
    out[0] = c
    out[1] = s * phi0
    out[2] = s * phi1
    out[3] = s * phi2


@njit(cache=True)
def quat_log(q, out):
    """out = Log(q): rotation vector (rad) of unit quaternion q, shortest rotation."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    nv = np.sqrt(x * x + y * y + z * z)
    if nv < out.dtype.type(1e-7):
        k = out.dtype.type(2.0) / w
    else:
        k = out.dtype.type(2.0) * np.arctan2(nv, w) / nv
    out[0] = k * x
    out[1] = k * y
    out[2] = k * z


@njit(cache=True)
def quat_normalise(q):
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    q[0] /= n
    q[1] /= n
    q[2] /= n
    q[3] /= n


@njit(cache=True)
def quat_to_rot(q, R):
    """R(q): 3×3 rotation matrix with v_n = R v_b for q = q_nb."""
    one = R.dtype.type(1.0)
    two = R.dtype.type(2.0)
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = one - two * (y * y + z * z)
    R[0, 1] = two * (x * y - w * z)
    R[0, 2] = two * (x * z + w * y)
    R[1, 0] = two * (x * y + w * z)
    R[1, 1] = one - two * (x * x + z * z)
    R[1, 2] = two * (y * z - w * x)
    R[2, 0] = two * (x * z - w * y)
    R[2, 1] = two * (y * z + w * x)
    R[2, 2] = one - two * (x * x + y * y)


@njit(cache=True)
def quat_to_euler(q, out):
    """ZYX Euler angles (roll, pitch, yaw) in rad of q_nb; pitch clamped at ±90°."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    one = out.dtype.type(1.0)
    two = out.dtype.type(2.0)
    out[0] = np.arctan2(two * (w * x + y * z), one - two * (x * x + y * y))
    s = two * (w * y - z * x)
    if s > one:
        s = one
    elif s < -one:
        s = -one
    out[1] = np.arcsin(s)
    out[2] = np.arctan2(two * (w * z + x * y), one - two * (y * y + z * z))


@njit(cache=True)
def euler_to_quat(roll, pitch, yaw, out):
    """q_nb from ZYX Euler angles (rad): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    half = out.dtype.type(0.5)
    cr, sr = np.cos(half * roll), np.sin(half * roll)
    cp, sp = np.cos(half * pitch), np.sin(half * pitch)
    cy, sy = np.cos(half * yaw), np.sin(half * yaw)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = sr * cp * cy - cr * sp * sy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy


@njit(cache=True)
def skew(v0, v1, v2, S):
    """S = [v]×, so that S @ u = v × u."""
    zero = S.dtype.type(0.0)
    S[0, 0] = zero
    S[0, 1] = -v2
    S[0, 2] = v1
    S[1, 0] = v2
    S[1, 1] = zero
    S[1, 2] = -v0
    S[2, 0] = -v1
    S[2, 1] = v0
    S[2, 2] = zero


# ---- scalar forms: return tuples, so hot kernels keep everything in registers (no views) ----
@njit(cache=True)
def quat_mul_s(aw, ax, ay, az, bw, bx, by, bz):
    """(a ⊗ b) as a (w, x, y, z) tuple."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@njit(cache=True)
def quat_exp_s(like, phi0, phi1, phi2):
    """Exp(φ) as a (w, x, y, z) tuple; ``like`` is any array of the working dtype."""
    one = like.dtype.type(1.0)
    half = like.dtype.type(0.5)
    th2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    if th2 < like.dtype.type(1e-8):
        s = half - th2 * like.dtype.type(1.0 / 48.0)
        c = one - th2 * like.dtype.type(0.125)
    else:
        th = np.sqrt(th2)
        s = np.sin(half * th) / th
        c = np.cos(half * th)
    return c, s * phi0, s * phi1, s * phi2


@njit(cache=True)
def quat_expm1_s(like, phi0, phi1, phi2):
    """Exp(φ) − [1, 0, 0, 0] as a tuple, without the cancellation of cos(θ/2) − 1.

    cos(θ/2) − 1 = −2 sin²(θ/4): exact to rounding even when θ is 10⁻⁴ rad in float32.
    """
    half = like.dtype.type(0.5)
    two = like.dtype.type(2.0)
    th2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    if th2 < like.dtype.type(1e-8):
        s = half - th2 * like.dtype.type(1.0 / 48.0)
        cm1 = -th2 * like.dtype.type(0.125) + th2 * th2 * like.dtype.type(1.0 / 384.0)
    else:
        th = np.sqrt(th2)
        s = np.sin(half * th) / th
        s4 = np.sin(like.dtype.type(0.25) * th)
        cm1 = -two * s4 * s4
    return cm1, s * phi0, s * phi1, s * phi2


@njit(cache=True)
def quat_rot_s(like, w, x, y, z):
    """R(q) as a row-major 9-tuple (r00, r01, r02, r10, ..., r22)."""
    one = like.dtype.type(1.0)
    two = like.dtype.type(2.0)
    return (one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
            two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
            two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y))


@njit(cache=True)
def quat_log_s(like, w, x, y, z):
    """Log(q) of a unit quaternion as a tuple (rad), shortest rotation."""
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    nv = np.sqrt(x * x + y * y + z * z)
    if nv < like.dtype.type(1e-7):
        k = like.dtype.type(2.0) / w
    else:
        k = like.dtype.type(2.0) * np.arctan2(nv, w) / nv
    return k * x, k * y, k * z
