"""The estimator's own log for consistency checks: the delayed-horizon state and its covariance.

PX4 logs ``estimator_states`` (state vector and covariance diagonal) for the same purpose. The
covariance belongs to the delayed-horizon state ``x`` at ``t_horizon_us``, not to the
current-time output (the output predictor carries no covariance), so NEES compares ``x`` and
``P`` against the truth at ``t_horizon_us``.

Arrays are preallocated for ``n_max`` epochs: ``t_us`` (int64, the log time), ``t_horizon_us``,
``x`` (n, nx), ``P`` (n, ndx, ndx), ``baro_offset_m`` (n,); ``n`` rows are filled.
"""

from __future__ import annotations

import numpy as np


class StateLog:
    def __init__(self, est_task, n_max: int):
        f = est_task.filter
        self.est = est_task
        self.layout = f.layout
        nx, ndx = f.layout.nx, f.layout.ndx
        self.t_us = np.zeros(n_max, np.int64)
        self.t_horizon_us = np.zeros(n_max, np.int64)
        self.x = np.zeros((n_max, nx))
        self.P = np.zeros((n_max, ndx, ndx))
        self.baro_offset_m = np.full(n_max, np.nan)
        self.n = 0

    def record(self, t_us: int) -> None:
        f = self.est.filter
        if not f.initialised or self.n >= self.t_us.shape[0]:
            return
        i = self.n
        self.t_us[i] = t_us
        self.t_horizon_us[i] = f.t_horizon_us      # estimator.api.NavFilter
        self.x[i] = f.x
        self.P[i] = f.P
        if self.est.baro_offset_m is not None:
            self.baro_offset_m[i] = self.est.baro_offset_m
        self.n += 1

    def arrays(self) -> dict:
        n = self.n
        return {"layout": self.layout, "t_us": self.t_us[:n], "t_horizon_us": self.t_horizon_us[:n],
                "x": self.x[:n], "P": self.P[:n], "baro_offset_m": self.baro_offset_m[:n]}
