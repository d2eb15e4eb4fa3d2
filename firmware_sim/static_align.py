"""Gyro-bias prior from a stationary start: the mean gyro over the alignment samples.

The alignment already assumes the vehicle is unaccelerated while it averages the accelerometer for tilt
(estimator_task.py). When it is also not rotating, the mean gyro over the same samples is the gyro bias
(plus the Earth rate, 7e-5 rad/s, below a MEMS gyro's noise), so the filter can start from it instead of
from zero: a real board's turn-on bias (0.26°/s on roll in the shared CubeOrange log) would otherwise tilt
the attitude by a degree in the seconds the filter needs to learn it. The start counts as stationary
when each gyro axis' standard deviation over the window is below ``MAX_STD_RPS`` and the mean rate below
``MAX_MEAN_RPS`` (a hand-held or flying start gives no prior), and the mean is used only when its standard
error std/√n is below ``MAX_SE_RPS``: a noisier gyro or a shorter window would start the filter from
its noise (the SITL logs' gyros, 0.006 rad/s per sample, need ~140 samples; the MEKF aligns after 50).

Opt-in (``FirmwareConfig.static_gyro_bias``, set by the log replay): a simulated run starts from a zero
bias as before.
"""

from __future__ import annotations

import numpy as np

MAX_STD_RPS = 0.01       # per axis over the alignment window (a MEMS gyro at 200 Hz: ~0.002)
MAX_MEAN_RPS = 0.05      # 3°/s: larger is a rotation, not a bias
MAX_SE_RPS = 0.0005      # standard error of the mean: 0.03°/s


class StaticGyroBias:
    def __init__(self):
        self._sum = np.zeros(3)
        self._sq = np.zeros(3)
        self._n = 0
        self.prior_rps = None

    def add(self, gyro_b_rps) -> None:
        g = np.asarray(gyro_b_rps, float)
        self._sum += g
        self._sq += g * g
        self._n += 1

    def prior(self):
        """The mean gyro (rad/s, body FRD) if the samples so far were stationary, else None."""
        if self._n < 2:
            return None
        mean = self._sum / self._n
        std = np.sqrt(np.maximum(self._sq / self._n - mean * mean, 0.0))
        if (np.all(std < MAX_STD_RPS) and np.all(np.abs(mean) < MAX_MEAN_RPS)
                and np.all(std / np.sqrt(self._n) < MAX_SE_RPS)):
            self.prior_rps = mean
            return mean
        return None

    def report(self) -> dict:
        return {"samples": self._n, "gyro_bias_prior_rps": None if self.prior_rps is None
                else [float(v) for v in self.prior_rps]}
