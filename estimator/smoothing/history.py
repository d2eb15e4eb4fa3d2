"""ESKF history for the manifold RTS, recorded at the covariance-prediction rate (100 Hz).

What the filter must log, per covariance-prediction epoch k (time t_k, every ``cov_decim`` IMU
samples, i.e. 10 ms by default):

    t_us[k]             int64, the epoch time (delayed horizon, where the covariance lives)
    x_p[k], P_p[k]      nominal state (nx) and covariance (ndx²) right after the covariance
                        prediction into t_k, *before* any fusion at t_k (the prior)
    Phi[k]              the transition that prediction applied, t_{k−1} → t_k (ndx²), i.e.
                        ``eskf_jacobians.discrete_F`` at the propagated nominal state with the
                        bias-corrected mean rate ω̄ = ω̄_m − b̂_g and force f̄ = f̄_m − b̂_a of the
                        interval (exactly what ``cov_predict`` uses)
    x_f[k], P_f[k]      nominal state and covariance after every fusion assigned to t_k
                        (the posterior), i.e. just before the next covariance prediction

Record 0 has only x_f/P_f. A fusion between two predictions belongs to the later epoch's
posterior; its sample time must not be earlier than t_{k−1} (the filter fuses at the delayed
horizon, so this holds by construction). 6000 epochs (60 s) of the 22-state filter are
~70 MB in float64; a long run can store Φ's 6 driving means instead (Φ is a function of x_p and
(ω̄, f̄)) or P's upper triangle.

``EskfHistory`` owns preallocated arrays; ``step_direct`` drives an ``Eskf`` read-only through
its public ``predict_direct``/``fuse_direct`` helpers and records one epoch (tests, post-flight
replays). The firmware's estimator task would call ``log_prior``/``log_posterior`` itself.
"""

from __future__ import annotations

import numpy as np

from estimator.core.layout import StateLayout
from estimator.core.params import PRM
from estimator.eskf.filter import Eskf, fuse_direct, predict_direct
from estimator.eskf.jacobians import discrete_F
from estimator.smoothing.rts import rts_eskf


class EskfHistory:
    """Preallocated history of ``n_max`` epochs for one layout; ``n`` epochs are filled."""

    def __init__(self, layout: StateLayout, n_max: int):
        nx, n = layout.nx, layout.ndx
        self.layout = layout
        self.t_us = np.zeros(n_max, np.int64)
        self.x_p = np.zeros((n_max, nx))
        self.P_p = np.zeros((n_max, n, n))
        self.Phi = np.zeros((n_max, n, n))
        self.x_f = np.zeros((n_max, nx))
        self.P_f = np.zeros((n_max, n, n))
        self.n = 0

    def log_prior(self, t_us: int, x, P, Phi) -> None:
        """Open epoch ``n`` with its prior (after the covariance prediction) and transition."""
        k = self.n
        if k >= self.t_us.shape[0]:
            raise ValueError(f"history full ({k} epochs)")
        self.t_us[k] = t_us
        self.x_p[k] = x
        self.P_p[k] = P
        self.Phi[k] = Phi

    def log_posterior(self, x, P) -> None:
        """Close epoch ``n`` with its posterior (after the fusions at that epoch)."""
        k = self.n
        self.x_f[k] = x
        self.P_f[k] = P
        self.n = k + 1

    def smooth(self):
        """Manifold RTS over the filled epochs: (x_s (n, nx), P_s (n, ndx, ndx))."""
        k = self.n
        x_s, P_s, _ = rts_eskf(self.layout, self.x_f[:k], self.P_f[:k], self.x_p[:k], self.P_p[:k], self.Phi[:k])
        return x_s, P_s


def transition(f: Eskf, gyro_mean_b_rps, accel_mean_b_mps2, dt_s: float) -> np.ndarray:
    """Φ of the covariance prediction just applied to ``f`` (read-only): discrete_F at f.x."""
    L = f.layout
    x = np.asarray(f.x, np.float64)
    w = np.asarray(gyro_mean_b_rps, np.float64) - x[L.x["gyro_bias"]]
    a = np.asarray(accel_mean_b_mps2, np.float64) - x[L.x["accel_bias"]]
    return discrete_F(L, x, w, a, dt_s, float(f.prm[PRM["gnss_bias_tau"]]))


def step_direct(f: Eskf, hist: EskfHistory, t_us: int, gyro_mean_b_rps, accel_mean_b_mps2, dt_s: float,
                meas=()) -> list[int]:
    """Predict ``f`` over dt with the interval's mean IMU sample, log the prior, fuse, log the posterior.

    ``meas`` holds (kind, z, var) fused at ``t_us``. Returns the FUSE_* codes.
    """
    predict_direct(f, gyro_mean_b_rps, accel_mean_b_mps2, dt_s)
    hist.log_prior(t_us, f.x, f.P, transition(f, gyro_mean_b_rps, accel_mean_b_mps2, dt_s))
    codes = [fuse_direct(f, kind, t_us, z, var) for kind, z, var in meas]
    hist.log_posterior(f.x, f.P)
    return codes
