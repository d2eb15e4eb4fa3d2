"""Alignment and aiding without GNSS: accel + mag alignment and a constant-position pseudo-measurement.

A bench or indoor log has no GNSS fix, but the ESKF-family filters (eskf, eskf15, iekf, inekf, ukfm) align
from a fix and need an absolute position aid to keep the velocity, and through it the tilt, bounded. As
EKF2 does when it has no aiding ("fake position"), the estimator task then:

* aligns from the mean accelerometer (tilt) and the latest magnetometer sample (heading) alone, at zero
  position and velocity with ``sigma_pos_m`` / the filter's own velocity σ, and sets the baro offset so the
  baro height is 0 there (when a baro sample came in);
* fuses the alignment position as a GNSS-position measurement every ``period_us`` with 1-σ ``sigma_pos_m``
  per axis. An unaccelerated vehicle can then only explain the accelerometer by the right tilt; a vehicle
  moved by hand stays within about that σ of where it started.

Position and velocity are then not meaningful (the report says so, and they are not scored). The
attitude-only MEKF needs none of this (it aligns from accel + mag and takes the accelerometer as its tilt
reference when no GNSS velocity comes).

Used by ``EstimatorTask`` through two calls (its only hooks): ``on_imu(task, t_us)`` after each accepted IMU
sample and ``aligned(task)``. Tuning: ``sigma_pos_m`` = 0.5 m (EKF2 fuses its fake position with 0.5 m when
not flying, ``EKF2_NOAID_NOISE`` = 10 m in the air); 5 Hz, a GNSS rate.
"""

from __future__ import annotations

import numpy as np

SIGMA_POS_M = 0.5
PERIOD_US = 200_000


class ConstantPositionAid:
    def __init__(self, sigma_pos_m: float = SIGMA_POS_M, period_us: int = PERIOD_US):
        self.sigma_pos_m = float(sigma_pos_m)
        self.period_us = int(period_us)
        self._p0 = np.zeros(3)
        self._var = (self.sigma_pos_m ** 2,) * 3
        self._t_next_us = None
        self.n_fused = 0
        self.t_align_us = None

    def on_imu(self, task, t_us: int) -> None:
        """After an accepted IMU sample: align when ready, then push the pseudo-measurement at its rate."""
        f = task.filter
        if not f.initialised:
            self._try_align(task, t_us)
            return
        if t_us >= self._t_next_us:
            # sampled now: the delayed horizon fuses it when it gets there, like any other measurement
            task._push("gnss_pos", t_us, self._p0, self._var)
            self.n_fused += 1
            self._t_next_us = t_us + self.period_us

    def _try_align(self, task, t_us: int) -> None:
        if task._acc_n < task.align_samples or task._mag_last is None:
            return
        acc_mean = task._acc_sum / task._acc_n
        baro = task._baro_last_m
        s = self.sigma_pos_m
        task.filter.initialise(t_us, acc_mean, task._mag_last, self._p0, np.zeros(3), gnss_sigma=(s, s, s),
                               baro_from_gnss=baro is not None)
        if baro is not None:
            task.baro_offset_m = baro
        self.t_align_us = t_us
        self._t_next_us = t_us + self.period_us

    def report(self) -> dict:
        return {"kind": "constant_position", "sigma_pos_m": self.sigma_pos_m, "rate_hz": 1e6 / self.period_us,
                "fused": self.n_fused, "t_align_us": self.t_align_us}
