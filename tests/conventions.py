"""Conversions to the JPL quaternion / left-perturbation conventions of other libraries.

Test code (tests/test_conventions.py checks them against scipy and the definitions): no filter
or tool converts at run time, so the conversions live with the tests until one does.

Ours (CONVENTIONS.md): Hamilton ``q_nb = [w, x, y, z]`` (body → NED), right error
``q = q̂ ⊗ Exp(δθ_b)`` with δθ in the body frame.

JPL (Trawny & Roumeliotis 2005; used by OpenVINS and MSCKF): ``q̄ = [x, y, z, w]``, product
``p̄ ⊗_J q̄`` with the sign of the cross product flipped, rotation matrix
``C(q̄) = (2w² − 1) I − 2w [v]× + 2 v vᵀ`` which maps *global to local*. So:

* the JPL global-to-body quaternion ``q̄_GtoI`` has the same four numbers as our ``q_nb``,
  only reordered (C(q̄_GtoI) = R_nbᵀ);
* the JPL left error ``q̄ = δq̄ ⊗_J q̂̄`` with ``δq̄ ≈ [½ δθ, 1]`` is our right error with the same
  body-frame δθ (⊗_J of JPL numbers is ⊗ of Hamilton numbers in the other order);
* a Hamilton *left* (nav-frame) error ``q = Exp(δθ_n) ⊗ q̂`` relates by ``δθ_b = R_nbᵀ δθ_n``.
"""

from __future__ import annotations

import numpy as np


def hamilton_to_jpl(q_nb_wxyz) -> np.ndarray:
    """Our Hamilton q_nb [w,x,y,z] → JPL q̄_GtoI [x,y,z,w] (the same rotation)."""
    w, x, y, z = np.asarray(q_nb_wxyz, float)
    return np.array([x, y, z, w])


def jpl_to_hamilton(q_jpl_xyzw) -> np.ndarray:
    """JPL q̄_GtoI [x,y,z,w] → our Hamilton q_nb [w,x,y,z]."""
    x, y, z, w = np.asarray(q_jpl_xyzw, float)
    return np.array([w, x, y, z])


def jpl_rotation(q_jpl_xyzw) -> np.ndarray:
    """C(q̄) of a JPL quaternion (global → local)."""
    v = np.asarray(q_jpl_xyzw[:3], float)
    w = float(q_jpl_xyzw[3])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return (2 * w * w - 1) * np.eye(3) - 2 * w * vx + 2 * np.outer(v, v)


def jpl_product(p, q) -> np.ndarray:
    """p̄ ⊗_J q̄ for JPL quaternions [x,y,z,w]."""
    pv, pw = np.asarray(p[:3], float), float(p[3])
    qv, qw = np.asarray(q[:3], float), float(q[3])
    v = pw * qv + qw * pv - np.cross(pv, qv)
    return np.array([*v, pw * qw - pv @ qv])


def left_to_right_error(q_nb_wxyz, dtheta_n, P_n=None):
    """Nav-frame (left) attitude error and covariance → body-frame (right): δθ_b = R_nbᵀ δθ_n."""
    R = _rot(q_nb_wxyz)
    d = R.T @ np.asarray(dtheta_n, float)
    return d if P_n is None else (d, R.T @ np.asarray(P_n, float) @ R)


def right_to_left_error(q_nb_wxyz, dtheta_b, P_b=None):
    """Body-frame (right) attitude error and covariance → nav-frame (left): δθ_n = R_nb δθ_b."""
    R = _rot(q_nb_wxyz)
    d = R @ np.asarray(dtheta_b, float)
    return d if P_b is None else (d, R @ np.asarray(P_b, float) @ R.T)


def _rot(q):
    w, x, y, z = np.asarray(q, float)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
