"""Alignment and aiding without GNSS: accel + mag alignment and a constant-position pseudo-measurement.

A bench or indoor log has no GNSS fix (and a SITL log may get its first fix only after seconds), but the
ESKF-family filters (eskf, eskf15, iekf, inekf, ukfm) align from a fix and need an absolute aid to keep the
velocity, and through it the tilt, bounded. As EKF2 does when it has no aiding ("fake position"):

* when the accelerometer and magnetometer are ready and no 3-D fix has come for ``wait_us``, the filter
  aligns from the mean accelerometer (tilt) and the latest magnetometer sample (heading) alone, at zero
  position and velocity (1-σ ``sigma_pos_m``), and the baro offset makes the baro height 0 there;
* while no real fix has come for ``FIX_TIMEOUT_US``, the alignment position is fused as a GNSS-position
  measurement every ``period_us`` with 1-σ ``sigma_pos_m`` per axis: an unaccelerated vehicle can then only
  explain its accelerometer by the right tilt, and one moved by hand stays within about that σ of where it
  started. Real fixes, when they come, take over (home is the first fix, so the origins agree for a
  vehicle that has not moved).
* the attitude-only MEKF aligns itself from accel + mag; its tilt reference is a velocity sequence (GNSS
  velocity differences against the integrated accelerometer, estimator/mekf/filter.py), so it gets a zero-velocity
  fix (1-σ ``sigma_vel_mps``) at the same rate instead. Without it the hand-moved log's MEKF put the
  dynamic accelerations of the motion into its accelerometer bias and kept a 2.7° roll offset.

Position and velocity are then not meaningful (the replay's report says so and does not score them).

Used by ``EstimatorTask`` through its hooks ``on_imu(task, t_us)`` (after each accepted IMU sample) and
``on_gnss(t_us)`` (every valid 3-D fix). Tuning: ``sigma_pos_m`` = 0.5 m (EKF2 fuses its fake position with
0.5 m when not flying; ``EKF2_NOAID_NOISE`` = 10 m in the air), ``sigma_vel_mps`` = 0.5 m/s, 5 Hz.
"""

from __future__ import annotations

import numpy as np

SIGMA_POS_M = 0.5
SIGMA_VEL_MPS = 0.5
PERIOD_US = 200_000
WAIT_US = 1_000_000          # accel + mag ready and no 3-D fix for this long: align without GNSS
FIX_TIMEOUT_US = 1_000_000   # no real fix for this long: the pseudo-measurement (re)starts


class ConstantPositionAid:
    def __init__(self, sigma_pos_m: float = SIGMA_POS_M, sigma_vel_mps: float = SIGMA_VEL_MPS,
                 period_us: int = PERIOD_US, wait_us: int = WAIT_US):
        self.sigma_pos_m = float(sigma_pos_m)
        self.sigma_vel_mps = float(sigma_vel_mps)
        self.period_us = int(period_us)
        self.wait_us = int(wait_us)
        self._p0 = np.zeros(3)
        self._v0 = np.zeros(3)
        self._var_p = (self.sigma_pos_m ** 2,) * 3
        self._var_v = (self.sigma_vel_mps ** 2,) * 3
        self._t_next_us = None
        self._t_ready_us = None
        self._t_fix_us = None
        self.n_fused = 0
        self.t_align_us = None
        self.aligned_without_gnss = False

    def on_gnss(self, t_us: int) -> None:
        """A valid 3-D fix reached the task (before or after alignment)."""
        self._t_fix_us = t_us

    def on_imu(self, task, t_us: int) -> None:
        """After an accepted IMU sample: align when due, then push the pseudo-measurement at its rate."""
        f = task.filter
        if not f.initialised:
            if not task.attitude_only:          # the MEKF aligns itself from accel + mag
                self._try_align(task, t_us)
            return
        if self._t_next_us is None:             # aligned (by the task or here) at this sample
            self.t_align_us = t_us
            self._t_next_us = t_us
        if self._t_fix_us is not None and t_us - self._t_fix_us < FIX_TIMEOUT_US:
            return                              # real fixes are coming
        if t_us >= self._t_next_us:
            if task.attitude_only:              # the MEKF's tilt reference (estimator/mekf/nav.py)
                task._push("gnss_vel", t_us, self._v0, self._var_v)
            else:
                # sampled now: the delayed horizon fuses it when it gets there, like any other measurement
                task._push("gnss_pos", t_us, self._p0, self._var_p)
            self.n_fused += 1
            self._t_next_us = t_us + self.period_us

    def _try_align(self, task, t_us: int) -> None:
        if task._acc_n < task.align_samples or task._mag_last is None:
            return
        if self._t_ready_us is None:
            self._t_ready_us = t_us
        if self._t_fix_us is not None or t_us - self._t_ready_us < self.wait_us:
            return                              # a fix came, or may still come: the task's GNSS alignment
        baro = task._baro_last_m
        # initialise() reads gnss_sigma as a fix's total σ (white + the Gauss-Markov bias it correlates the
        # position with); with σ_p alone the bias share would be capped at σ_p² and P would be singular
        # (the UKF-M's Cholesky then fails on every update)
        c, s2 = task.filter.cfg, self.sigma_pos_m ** 2
        sig = (np.sqrt(s2 + c.gnss_bias_sigma ** 2),) * 2 + (np.sqrt(s2 + c.gnss_bias_sigma_d ** 2),)
        task.filter.initialise(t_us, task._acc_sum / task._acc_n, task._mag_last, self._p0, np.zeros(3),
                               gnss_sigma=sig, baro_from_gnss=baro is not None, **task.gyro_prior())
        if baro is not None:
            task.baro_offset_m = baro
        self.aligned_without_gnss = True

    def report(self) -> dict:
        return {"kind": "constant_position" if self.sigma_pos_m else "zero_velocity",
                "sigma_pos_m": self.sigma_pos_m, "sigma_vel_mps": self.sigma_vel_mps,
                "rate_hz": 1e6 / self.period_us, "pseudo_measurements": self.n_fused,
                "t_align_us": self.t_align_us, "aligned_without_gnss": self.aligned_without_gnss}
