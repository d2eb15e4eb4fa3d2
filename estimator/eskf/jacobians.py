"""ESKF error-dynamics Jacobians in matrix form (NumPy): the reference for the sparse kernels.

Right (body-frame) attitude error, q = q̂ ⊗ Exp(δθ). With ω = ω_m − b̂_g, f = f_m − b̂_a, R = R(q̂):

    δẋ = A δx + G w,   w = [n_g, n_a, n_bg, n_ba, n_mag, n_baro, n_gm] (present blocks only)

    J_θθ = −[ω]×   J_θbg = −I        J_vθ = −R [f]×   J_vba = −R   J_pv = I
    J_gnss,gnss = −I/τ               (first-order Gauss-Markov GNSS position error)
    G: δθ̇ ∋ −n_g,  δv̇ ∋ −R n_a,  each bias block ∋ its own random-walk noise

``discrete_F`` is exactly the transition ``cov_predict`` applies (F_θθ = Exp(−ω Δt) and first
order elsewhere), so the sparse kernel can be checked against a dense F P Fᵀ + Q.
These run once per test or report, never in the 1 kHz loop.
"""

from __future__ import annotations

import numpy as np

from estimator.core.layout import StateLayout
from estimator.core.params import PRM


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rotvec_to_matrix(phi):
    th = np.linalg.norm(phi)
    K = _skew(phi)
    if th < 1e-9:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K


NOISE_BLOCKS = (("gyro", "att"), ("accel", "vel"), ("gyro_bias", "gyro_bias"), ("accel_bias", "accel_bias"),
                ("mag_bias", "mag_bias"), ("baro_bias", "baro_bias"), ("gnss_bias", "gnss_bias"))


def noise_layout(L: StateLayout) -> dict[str, slice]:
    """Slices of the noise vector w for the blocks present in L."""
    out, k = {}, 0
    for name, blk in NOISE_BLOCKS:
        if L.has(blk):
            d = L.dx[blk].stop - L.dx[blk].start
            out[name] = slice(k, k + d)
            k += d
    return out


def J_errdot_err(L: StateLayout, x, omega_m, f_m, tau_gnss_s: float) -> np.ndarray:
    """Continuous-time A = ∂δẋ/∂δx at δx = 0."""
    d = L.dx
    q = x[L.x["att"]]
    w = omega_m - x[L.x["gyro_bias"]]
    f = f_m - x[L.x["accel_bias"]]
    R = _rot(q)
    A = np.zeros((L.ndx, L.ndx))
    A[d["att"], d["att"]] = -_skew(w)
    A[d["att"], d["gyro_bias"]] = -np.eye(3)
    A[d["vel"], d["att"]] = -R @ _skew(f)
    A[d["vel"], d["accel_bias"]] = -R
    A[d["pos"], d["vel"]] = np.eye(3)
    if L.has("gnss_bias"):
        A[d["gnss_bias"], d["gnss_bias"]] = -np.eye(3) / tau_gnss_s
    return A


def J_errdot_noise(L: StateLayout, x) -> np.ndarray:
    """Continuous-time G = ∂δẋ/∂w."""
    nl = noise_layout(L)
    nw = max(s.stop for s in nl.values())
    G = np.zeros((L.ndx, nw))
    R = _rot(x[L.x["att"]])
    G[L.dx["att"], nl["gyro"]] = -np.eye(3)
    G[L.dx["vel"], nl["accel"]] = -R
    for name, blk in NOISE_BLOCKS[2:]:
        if name in nl:
            G[L.dx[blk], nl[name]] = np.eye(L.dx[blk].stop - L.dx[blk].start)
    return G


def discrete_F(L: StateLayout, x, omega, f, dt: float, tau_gnss_s: float) -> np.ndarray:
    """The transition cov_predict applies over dt for corrected mean rate ω and force f."""
    d = L.dx
    R = _rot(x[L.x["att"]])
    F = np.eye(L.ndx)
    F[d["att"], d["att"]] = _rotvec_to_matrix(omega * dt).T
    F[d["att"], d["gyro_bias"]] = -np.eye(3) * dt
    F[d["vel"], d["att"]] = -R @ _skew(f) * dt
    F[d["vel"], d["accel_bias"]] = -R * dt
    F[d["pos"], d["vel"]] = np.eye(3) * dt
    if L.has("gnss_bias"):
        F[d["gnss_bias"], d["gnss_bias"]] = np.eye(3) * np.exp(-dt / tau_gnss_s)
    return F


def discrete_Q(L: StateLayout, prm, dt: float) -> np.ndarray:
    """Q_d = Q_c·Δt for the white/random-walk parts, σ²(1 − e^{−2Δt/τ}) for the GM bias."""
    d = L.dx
    Q = np.zeros((L.ndx, L.ndx))

    def put(blk, var):
        s = d[blk]
        Q[s, s] = np.diag(np.broadcast_to(var, (s.stop - s.start,)))
    put("att", prm[PRM["gyro_noise"]] ** 2 * dt)
    put("vel", prm[PRM["accel_noise"]] ** 2 * dt)
    put("gyro_bias", prm[PRM["gyro_bias_rw"]] ** 2 * dt)
    put("accel_bias", prm[PRM["accel_bias_rw"]] ** 2 * dt)
    if L.has("mag_bias"):
        put("mag_bias", prm[PRM["mag_bias_rw"]] ** 2 * dt)
    if L.has("baro_bias"):
        put("baro_bias", prm[PRM["baro_bias_rw"]] ** 2 * dt)
    if L.has("gnss_bias"):
        one_m = 1 - np.exp(-2 * dt / prm[PRM["gnss_bias_tau"]])
        sh, sd = prm[PRM["gnss_bias_sigma"]], prm[PRM["gnss_bias_sigma_d"]]
        put("gnss_bias", np.array([sh * sh, sh * sh, sd * sd]) * one_m)
    return Q
