"""``kfsitl run --smooth``: post-flight RTS smoothing of an ESKF run, by replaying its input log.

The run logs what its filter was given (firmware_sim/input_log.py): every accepted IMU sample,
every measurement with its sample time, and the state and covariance the filter started from.
The replay drives a fresh ``Eskf`` with the run's own parameter array through the same compiled
predict and fusion kernels (``predict_direct`` / ``fuse_direct``), recording the history the
manifold RTS needs (estimator/smoothing/history.py) at the covariance-prediction rate: one epoch per 10 IMU
samples (100 Hz), split where a measurement's sample time falls, so every measurement is fused at
its own sample time. The replay predicts each epoch with the epoch's mean IMU sample (the online
filter integrates every sample); that changes the filtered estimate by far less than its σ.

The backward pass is ``estimator.smoothing.rts.rts_eskf``: δ = x̂_{k+1|N} ⊟ x̂_{k+1|k}, x̂_{k|N} = x̂_{k|k} ⊞ C_k δ,
C_k from a linear solve. The smoothed states are then put on estimate.csv's rows (linear in
velocity and position, slerp in attitude) and written to smoothed.csv with the same columns.

Memory: three ndx² matrices per epoch (≈ 12 kB for 22 states), so runs are limited to
``MAX_SMOOTH_S``.
"""

from __future__ import annotations

import numpy as np

MAX_SMOOTH_S = 300.0
EPOCH_SAMPLES = 10


def replay_history(log, layout: str, cfg, prm):
    """Replay ``log`` through a fresh ESKF and return its filled ``EskfHistory``."""
    from estimator.eskf.filter import Eskf
    from estimator.smoothing.history import EskfHistory, step_direct

    if log.x0 is None:
        raise ValueError("the filter never aligned: nothing to smooth")
    f = Eskf(cfg, layout=layout, dtype=np.float64)
    f.prm[:] = prm
    f.x[:] = log.x0
    f.P[:] = log.P0
    t_imu, imu = log.imu_arrays()
    keep = t_imu > log.t0_us
    t_imu, imu = t_imu[keep], imu[keep]
    meas = sorted((m for m in log.meas if m[0] > log.t0_us), key=lambda m: m[0])
    hist = EskfHistory(f.layout, t_imu.size // EPOCH_SAMPLES + len(meas) + 2)
    hist.log_prior(log.t0_us, f.x, f.P, np.eye(f.layout.ndx))
    hist.log_posterior(f.x, f.P)
    acc = np.zeros(6)
    n = 0
    t_start = log.t0_us
    mi = 0
    for k in range(t_imu.size):
        t_s = int(t_imu[k])
        acc += imu[k]
        n += 1
        due_meas = mi < len(meas) and meas[mi][0] <= t_s
        if n < EPOCH_SAMPLES and not due_meas and k + 1 < t_imu.size:
            continue
        fuse = []
        while mi < len(meas) and meas[mi][0] <= t_s:
            _, kind, z, var = meas[mi]
            fuse.append((kind, z, var))
            mi += 1
        mean = acc / n
        step_direct(f, hist, t_s, mean[:3], mean[3:], (t_s - t_start) * 1e-6, fuse)
        acc[:] = 0.0
        n = 0
        t_start = t_s
    return hist


def _slerp_rows(q0, q1, a):
    """Rows of q0 ⊗ Exp(a · Log(q0⁻¹ ⊗ q1)), [w, x, y, z]."""
    from scipy.spatial.transform import Rotation

    r0 = Rotation.from_quat(q0[:, [1, 2, 3, 0]])
    r1 = Rotation.from_quat(q1[:, [1, 2, 3, 0]])
    d = (r0.inv() * r1).as_rotvec()
    q = (r0 * Rotation.from_rotvec(d * a[:, None])).as_quat()
    q = q[:, [3, 0, 1, 2]]
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def _euler_sigma_deg(q, P_att):
    """1-σ roll, pitch, yaw (deg) per row, by the estimator task's own first-order formula."""
    from estimator.core.snapshot import euler_sigma_rad

    return np.degrees(np.array([euler_sigma_rad(q[i], P_att[i]) for i in range(q.shape[0])]).reshape(-1, 3))


def smooth_run(res) -> dict:
    """The smoothed estimate on the run's log rows: {"estimate": {...like res.estimate}, "valid": mask}."""
    from hil.truth import quat_to_euler_zyx

    log = res.raw.get("input_log")
    if log is None:
        raise ValueError("this run kept no input log (run with smooth=True)")
    hist = replay_history(log, res.config.filter, res.raw["filter_cfg"], res.raw["filter_prm"])
    x_s, P_s = hist.smooth()
    L = hist.layout
    t_k = hist.t_us[:hist.n]
    t = res.t_us
    valid = (t >= t_k[0]) & (t <= t_k[-1])
    i = np.clip(np.searchsorted(t_k, t[valid], side="right") - 1, 0, t_k.size - 2)
    a = (t[valid] - t_k[i]) / np.maximum(t_k[i + 1] - t_k[i], 1)
    sa, sv, sp = L.x["att"], L.x["vel"], L.x["pos"]
    n = t.size
    est = {k: np.full((n, 3), np.nan) for k in ("euler_deg", "p", "v", "sigma_euler_deg", "sigma_p")}
    est["q"] = np.full((n, 4), np.nan)
    q = _slerp_rows(x_s[i, sa], x_s[i + 1, sa], a)
    est["q"][valid] = q
    est["v"][valid] = x_s[i, sv] + a[:, None] * (x_s[i + 1, sv] - x_s[i, sv])
    est["p"][valid] = x_s[i, sp] + a[:, None] * (x_s[i + 1, sp] - x_s[i, sp])
    est["euler_deg"][valid] = np.degrees(np.column_stack(quat_to_euler_zyx(q)))
    near = np.where(a < 0.5, i, i + 1)
    da, dp = L.dx["att"], L.dx["pos"]
    est["sigma_euler_deg"][valid] = _euler_sigma_deg(q, P_s[near][:, da, da])
    est["sigma_p"][valid] = np.sqrt(np.maximum(np.diagonal(P_s[near][:, dp, dp], axis1=1, axis2=2), 0.0))
    return {"estimate": est, "valid": valid, "epochs": int(hist.n)}
