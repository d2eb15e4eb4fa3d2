"""NEES of an ESKF run against truth, per epoch and state subset (from the run's consistency log).

The run logs the delayed-horizon state and its covariance at 10 Hz (firmware_sim/state_log.py)
and the true sensor errors (hil/error_truth.py). Here the true nominal state is assembled in the
filter's own layout at each horizon time, and ``estimator.smoothing.consistency`` does the rest (error
``x_true ⊟ x̂`` with the right, body-frame attitude error; NEES per subset by Cholesky solves).

True values of the sensor-error blocks, matching the measurement models:
    gyro_bias, accel_bias   the IMU model's bias (turn-on + random walk + flicker)
    mag_bias                the hard iron (body frame)
    baro_bias               b such that (baro altitude − the firmware's alignment offset) = −p_d + b
    gnss_bias               the GNSS model's Gauss-Markov position error (NED)
"""

from __future__ import annotations

import numpy as np

from estimator.smoothing.consistency import nees_subsets
from firmware_sim.drivers import altitude_from_pressure
from hil.isa import pressure_from_altitude


def true_nominal(state_log: dict, truth_log) -> np.ndarray:
    """(n, nx) true nominal state at each logged horizon time, in the filter's layout."""
    L = state_log["layout"]
    t_h = state_log["t_horizon_us"]
    t, q_t, v_t, p_t = truth_log.trajectory()
    i = np.clip(np.searchsorted(t, t_h), 0, t.size - 1)
    if not np.array_equal(t[i], t_h):
        raise ValueError("horizon times are not on the truth's 1 ms grid")
    errs = truth_log.interpolate(t_h)           # [b_g(3), b_a(3), hard iron(3), baro drift, gnss gm(3)]
    x = np.array(state_log["x"], dtype=np.float64, copy=True)     # storage-only blocks keep the estimate's
    x[:, L.x["att"]] = q_t[i]
    x[:, L.x["vel"]] = v_t[i]
    x[:, L.x["pos"]] = p_t[i]
    x[:, L.x["gyro_bias"]] = errs[:, 0:3]
    x[:, L.x["accel_bias"]] = errs[:, 3:6]
    if L.has("mag_bias"):
        x[:, L.x["mag_bias"]] = errs[:, 6:9]
    if L.has("baro_bias"):
        pd = p_t[i, 2]
        h_sensor = truth_log.home_alt_m - pd + errs[:, 9]
        h_baro = np.array([altitude_from_pressure(pressure_from_altitude(h) + truth_log.baro_offset_pa)
                           for h in h_sensor])
        x[:, L.x["baro_bias"]] = (h_baro - state_log["baro_offset_m"] + pd)[:, None]
    if L.has("gnss_bias"):
        x[:, L.x["gnss_bias"]] = errs[:, 10:13]
    return x


def nees_per_epoch(state_log: dict, truth_log) -> dict:
    """{"t_us": horizon times (n,), "9dof"|"core15"|"full": NEES (n,)}."""
    from estimator.smoothing.consistency import error_state

    L = state_log["layout"]
    e = error_state(L, state_log["x"], true_nominal(state_log, truth_log))
    return {"t_us": state_log["t_horizon_us"], **nees_subsets(L, e, state_log["P"])}
