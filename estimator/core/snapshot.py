"""The published navigation state in one compiled call: what telemetry, zenoh and the logs read.

``nav_snapshot`` fills a float64 vector laid out by ``SNAP`` from a filter's current-time nominal
state ``xo`` and its covariance ``P`` (both in the filter's dtype, ESKF error coordinates):

    q      [w, x, y, z]  q_nb, Hamilton, body FRD → NED
    v      v_ned_mps                 p      p_ned_m
    sig_e  1-σ ZYX roll, pitch, yaw (rad): Σ_e = W P_θθ Wᵀ, ė = W ω (first order)
    sig_p  1-σ of p_ned_m (m)        omega  gyro − gyro bias, body FRD (rad/s)

One call of ~1 µs replaces a dozen NumPy views and small products per consumer (they cost
~10–25 µs each at 100–150 Hz). ``euler_sigma`` is the one Euler-σ formula of the project
(``euler_sigma_rad`` wraps it for Python callers: the estimator task's other filters, the smoother).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SNAP = {"q": slice(0, 4), "v": slice(4, 7), "p": slice(7, 10), "sig_e": slice(10, 13), "sig_p": slice(13, 16),
        "omega": slice(16, 19)}
SNAP_LEN = 19


@njit(cache=True)
def nav_snapshot(xo, P, ix_q, ix_v, ix_p, ix_bg, id_att, id_pos, gyro, out):
    """Fill ``out`` (float64, SNAP_LEN) from ``xo``/``P``; ``ix_*`` / ``id_*`` are block offsets."""
    w = float(xo[ix_q])
    x = float(xo[ix_q + 1])
    y = float(xo[ix_q + 2])
    z = float(xo[ix_q + 3])
    out[0], out[1], out[2], out[3] = w, x, y, z
    for k in range(3):
        out[4 + k] = xo[ix_v + k]
        out[7 + k] = xo[ix_p + k]
        d = float(P[id_pos + k, id_pos + k])
        out[13 + k] = math.sqrt(d) if d > 0.0 else 0.0
        out[16 + k] = gyro[k] - (xo[ix_bg + k] if ix_bg >= 0 else 0.0)
    euler_sigma(w, x, y, z, P, id_att, out, 10)


@njit(cache=True)
def euler_sigma(w, x, y, z, P, i0, out, k):
    """1-σ of ZYX roll, pitch, yaw (rad) into ``out[k:k+3]``: Σ_e = W P_θθ Wᵀ, ė = W ω (first order).

    ``P[i0:i0+3, i0:i0+3]`` is the covariance of the right, body-frame attitude error of q = [w, x, y, z].
    """
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    pitch = math.asin(max(-1.0, min(1.0, sp)))
    sr, cr = math.sin(roll), math.cos(roll)
    cp = max(math.cos(pitch), 1e-6)
    tp = math.sin(pitch) / cp
    W = ((1.0, sr * tp, cr * tp), (0.0, cr, -sr), (0.0, sr / cp, cr / cp))
    for i in range(3):
        wi = W[i]
        acc = 0.0
        for j in range(3):
            pj0 = float(P[i0 + j, i0])
            pj1 = float(P[i0 + j, i0 + 1])
            pj2 = float(P[i0 + j, i0 + 2])
            acc += wi[j] * (pj0 * wi[0] + pj1 * wi[1] + pj2 * wi[2])
        out[k + i] = math.sqrt(acc) if acc > 0.0 else 0.0


def euler_sigma_rad(q_nb, P_att) -> np.ndarray:
    """``euler_sigma`` for one attitude: q_nb [w, x, y, z] and its 3×3 error covariance → (3,) rad."""
    w, x, y, z = (float(v) for v in q_nb)
    out = np.empty(3)
    euler_sigma(w, x, y, z, np.ascontiguousarray(P_att, dtype=np.float64), 0, out, 0)
    return out


def fill_snapshot(out, q_nb, v_ned_mps, p_ned_m, P_nav, layout, gyro_b_rps, gyro_bias_rps) -> None:
    """``nav_snapshot`` in Python, for filters whose published state is not one ``xo``/``P`` pair.

    ``out`` float64 (SNAP_LEN); ``P_nav`` the covariance in ESKF coordinates over ``layout``'s tangent
    blocks (its ``att`` block is the right, body-frame attitude error of ``q_nb``); σ p is NaN for a
    layout without ``pos``; ω = gyro − gyro bias (rad/s, body FRD).
    """
    out[SNAP["q"]], out[SNAP["v"]], out[SNAP["p"]] = q_nb, v_ned_mps, p_ned_m
    s = layout.dx["att"]
    out[SNAP["sig_e"]] = euler_sigma_rad(q_nb, P_nav[s, s])
    if layout.has("pos"):
        s = layout.dx["pos"]
        out[SNAP["sig_p"]] = np.sqrt(np.maximum(np.diag(np.asarray(P_nav[s, s], float)), 0.0))
    else:
        out[SNAP["sig_p"]] = np.nan
    out[SNAP["omega"]] = np.asarray(gyro_b_rps, float) - gyro_bias_rps


def empty_snapshot() -> np.ndarray:
    return np.full(SNAP_LEN, np.nan)
