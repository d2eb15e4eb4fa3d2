"""Initial alignment from sensor data alone: tilt from the accelerometer, heading from the mag.

Conventions: body FRD, NED, Hamilton q_nb [w,x,y,z]. At rest or in unaccelerated flight the
accelerometer measures f_b = R_nbᵀ(−g_n) ≈ R_nbᵀ [0, 0, −g], so
    roll = atan2(−f_y, −f_z),  pitch = atan2(f_x, √(f_y² + f_z²)).
The magnetometer, levelled by that tilt, gives heading against the world-model field m_ned:
    ψ = atan2(m_n,y, m_n,x) − atan2(m_h,y, m_h,x).
"""

import math

import numpy as np


def tilt_from_accel(f_b_mps2) -> tuple[float, float]:
    fx, fy, fz = (float(v) for v in f_b_mps2)
    roll = math.atan2(-fy, -fz)
    pitch = math.atan2(fx, math.hypot(fy, fz))
    return roll, pitch


def heading_from_mag(m_b, roll: float, pitch: float, m_ned) -> float:
    """Yaw (rad) such that the levelled body field points along the world-model field."""
    mx, my, mz = (float(v) for v in m_b)
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    # m_h = R_y(pitch) R_x(roll) m_b : body field expressed in the heading-only (level) frame
    my_r = cr * my - sr * mz
    mz_r = sr * my + cr * mz
    mhx = cp * mx + sp * mz_r
    mhy = my_r
    dec = math.atan2(float(m_ned[1]), float(m_ned[0]))
    yaw = dec - math.atan2(mhy, mhx)
    return math.atan2(math.sin(yaw), math.cos(yaw))


def euler_to_quat_np(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy])


def initial_nominal(layout, accel_mean_b, mag_b, m_ned, p_ned_m, v_ned_mps) -> np.ndarray:
    """Nominal state (float64, ``layout.nx``, zero biases) aligned from sensor data: tilt from the mean
    specific force, heading from the magnetometer against ``m_ned``, position and velocity from a fix."""
    roll, pitch = tilt_from_accel(accel_mean_b)
    yaw = heading_from_mag(mag_b, roll, pitch, m_ned)
    x = np.zeros(layout.nx)
    x[layout.x["att"]] = euler_to_quat_np(roll, pitch, yaw)
    x[layout.x["vel"]] = v_ned_mps
    x[layout.x["pos"]] = p_ned_m
    return x


def initial_covariance(layout, cfg, gnss_sigma=(1.0, 1.0, 2.0), baro_from_gnss: bool = False) -> np.ndarray:
    """Initial error covariance (float64, layout order) of a filter aligned from sensor data alone.

    Shared by the ESKF and the InEKF (which maps it to its invariant error): attitude 1-σ tilt
    ``sigma0_tilt_rad`` (axes 1, 2) and heading ``sigma0_yaw_rad`` (axis 3), velocity, biases from
    ``cfg.sigma0_*``, position from the first GNSS fix whose total 1-σ is ``gnss_sigma`` (N, E, D).
    The fix creates correlations: p̂ = z = p + b + w gives δp = −(b + w) and δb_gnss = b, so
    P[δp, δb_gnss] = −σ_b² (σ_b² capped by the fix's own variance); with ``baro_from_gnss`` the baro
    offset was set from the same fix, so δb_baro = δp_d (+ baro noise) and P[δb_baro, δb_gnss,d] = −σ_b,d².
    """
    c, L = cfg, layout
    P = np.zeros((L.ndx, L.ndx))
    d = L.dx
    sp2 = np.asarray(gnss_sigma, float) ** 2
    P[d["att"], d["att"]] = np.diag([c.sigma0_tilt_rad ** 2] * 2 + [c.sigma0_yaw_rad ** 2])
    P[d["vel"], d["vel"]] = np.eye(3) * c.sigma0_vel_mps ** 2
    P[d["pos"], d["pos"]] = np.diag(sp2)
    P[d["gyro_bias"], d["gyro_bias"]] = np.eye(3) * c.sigma0_gyro_bias_rps ** 2
    P[d["accel_bias"], d["accel_bias"]] = np.eye(3) * c.sigma0_accel_bias_mps2 ** 2
    if L.has("mag_bias"):
        P[d["mag_bias"], d["mag_bias"]] = np.eye(3) * c.sigma0_mag_bias_gauss ** 2
    sb = np.array([c.gnss_bias_sigma] * 2 + [c.gnss_bias_sigma_d]) ** 2
    if L.has("gnss_bias"):
        sb = np.minimum(sb, sp2)
        P[d["gnss_bias"], d["gnss_bias"]] = np.diag(sb)
        P[d["pos"], d["gnss_bias"]] = -np.diag(sb)
        P[d["gnss_bias"], d["pos"]] = -np.diag(sb)
    if L.has("baro_bias"):
        ib, ipd = d["baro_bias"].start, d["pos"].start + 2
        if baro_from_gnss:
            P[ib, ib] = sp2[2] + c.baro_noise_m ** 2
            P[ib, ipd] = P[ipd, ib] = sp2[2]
            if L.has("gnss_bias"):
                ig = d["gnss_bias"].start + 2
                P[ib, ig] = P[ig, ib] = -sb[2]
        else:
            P[ib, ib] = c.sigma0_baro_bias_m ** 2
    return P
