"""The true values of the sensor errors a filter estimates, for consistency checks (NEES).

The sensor models keep their error processes as state; this reads them (never writes) after a
block has been processed, i.e. at the block's last sample. Between blocks the slow processes
(bias random walks, baro drift, the GNSS Gauss-Markov error with τ = 60 s) are interpolated
linearly; the bridge error that leaves is a few % of the filters' σ (see ``interpolate``).

The definitions match the estimator's measurement models (estimator/models/):
    gyro, accel:  y = ω (or f) + b + n                → ``gyro_bias_rps``, ``accel_bias_mps2``
    magnetometer: y = S R_nbᵀ m_ned + b + n           → ``hard_iron_gauss`` (soft iron S is not estimated)
    barometer:    h = alt(isa(h_amsl + drift) + offset) → ``baro_drift_m``, ``baro_offset_pa``
    GNSS:         p_gnss = p + b_gm + n_white           → ``gnss_gm_ned_m`` (the last fix's value)
"""

from __future__ import annotations

import numpy as np

FIELDS = ("gyro_bias_rps", "accel_bias_mps2", "hard_iron_gauss", "baro_drift_m", "gnss_gm_ned_m")


def sensor_errors(sensors) -> np.ndarray:
    """One row [b_g(3), b_a(3), hard iron(3), baro drift, GNSS GM(3)] = 13 values, now."""
    imu = sensors.imu
    b = imu.bias0 + imu.rw_state
    if imu.fl_state.size:
        b = b + imu.fl_state.sum(axis=1)
    return np.concatenate((b, sensors.mag.hard_iron, [sensors.baro.drift_m], sensors.gnss.gm))


class ErrorTruthLog:
    """Sensor-error truth at each block end, plus the 1 ms truth trajectory, for NEES at any time."""

    def __init__(self, sensors):
        self.sensors = sensors
        self.baro_offset_pa = float(sensors.baro.offset_pa)
        self.home_alt_m = float(sensors.baro.home_alt_m)
        self._t: list[int] = []
        self._e: list[np.ndarray] = []
        self._blocks: list[tuple] = []

    def after_block(self, tb) -> None:
        self._t.append(int(tb.t_us[-1]))
        self._e.append(sensor_errors(self.sensors))
        self._blocks.append((tb.t_us.copy(), tb.q_nb.copy(), tb.v_ned_mps.copy(), tb.p_ned_m.copy()))

    def trajectory(self):
        t = np.concatenate([b[0] for b in self._blocks])
        return t, np.concatenate([b[1] for b in self._blocks]), np.concatenate([b[2] for b in self._blocks]), \
            np.concatenate([b[3] for b in self._blocks])

    def interpolate(self, t_us: np.ndarray) -> np.ndarray:
        """(n, 13) sensor errors at ``t_us`` by linear interpolation between block ends."""
        tk = np.asarray(self._t, float)
        ek = np.asarray(self._e)
        return np.column_stack([np.interp(np.asarray(t_us, float), tk, ek[:, j]) for j in range(ek.shape[1])])

    def arrays(self) -> dict:
        """Everything NEES reads, as arrays: block-end ``t_us`` and errors (n, 13), the 1 ms trajectory."""
        if self._blocks:
            t, q, v, p = self.trajectory()
        else:
            t, q, v, p = np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3))
        return {"t_us": np.asarray(self._t, np.int64), "values": np.asarray(self._e, np.float64).reshape(-1, 13),
                "baro_offset_pa": self.baro_offset_pa, "home_alt_m": self.home_alt_m,
                "trajectory": (np.asarray(t, np.int64), q, v, p)}


class RecordedErrorTruth(ErrorTruthLog):
    """An ``ErrorTruthLog`` read back from a recorded sensor stream (hil/sensor_stream.py): complete, frozen."""

    def __init__(self, t_us, values, baro_offset_pa: float, home_alt_m: float, trajectory: tuple):
        self.sensors = None
        self.baro_offset_pa = float(baro_offset_pa)
        self.home_alt_m = float(home_alt_m)
        self._t = [int(x) for x in t_us]
        self._e = list(np.asarray(values, np.float64))
        self._blocks = [tuple(trajectory)]

    def after_block(self, tb) -> None:
        raise RuntimeError("a recorded error truth is complete: nothing is appended")
