"""UKF-M: the unscented filter on the manifold, a sigma-point peer of the ESKF.

``Ukfm`` owns the arrays and calls the compiled kernels of ukfm/kernels.py (see there for the
math). Same tuning (``EskfConfig``), same layouts (``eskf15``, ``eskf``), same right body-frame
retraction and the ESKF's own measurement models, so the two compare state by state. Direct
use (no delayed horizon)::

    u = Ukfm(EskfConfig(), layout="eskf15"); u.start(x0, P0)
    u.predict(gyro_mean_b_rps, accel_mean_b_mps2, dt_s)     # every covariance interval (10 ms)
    u.fuse("gnss_pos", z, var)                               # gnss_pos, gnss_vel, baro, mag
"""

from __future__ import annotations

import numpy as np

from estimator.core.params import PRM
from estimator.core.status import MEAS, MEAS_DIM
from estimator.eskf.filter import Eskf, EskfConfig
from estimator.ukfm import kernels as K

KINDS = ("gnss_pos", "gnss_vel", "baro", "mag")


class Ukfm:
    """UKF on the manifold over an ESKF layout, float64 or float32."""

    name = "ukfm"

    def __init__(self, config: EskfConfig | None = None, layout: str = "eskf15", dtype=np.float64,
                 alpha: float = 1.0):
        self.cfg = c = config or EskfConfig()
        ref = Eskf(c, layout, dtype)               # the ESKF's parameter array and layout: one source of truth
        self.layout = L = ref.layout
        self.prm = ref.prm.copy()
        self.dtype = dt = np.dtype(dtype)
        self.alpha = float(alpha)
        n, nx = L.ndx, L.nx
        self.x = np.zeros(nx, dt)
        self.x[L.x["att"].start] = 1.0
        self.P = np.eye(n, dtype=dt)
        self.qd = np.zeros(n, dt)
        self._qd_dt = None
        self.L = np.zeros((n, n), dt)
        self.Xs = np.zeros(nx, dt)
        self.xc = np.zeros(nx, dt)
        self.Xi = np.zeros((2 * n, n), dt)
        self.Ys = np.zeros((2 * n, 3), dt)
        self.yhat = np.zeros(3, dt)
        self.S = np.zeros((3, 3), dt)
        self.Pxy = np.zeros((n, 3), dt)
        self.u = np.zeros(3, dt)
        self.dxi = np.zeros(n, dt)
        self.z = np.zeros(3, dt)
        self.r = np.zeros(3, dt)
        self.mw = np.zeros(3, dt)
        self.yw = np.zeros(3, dt)
        self.Hw = np.zeros((3, n), dt)
        self.Hc = np.zeros((6, 12), dt)
        self.hcols = np.zeros(12, np.int64)
        self.Rw = np.zeros((3, 3), dt)

    def _discrete_q(self, dt_s: float) -> None:
        """Diagonal Q_d = Q_c·Δt (GM bias: σ²(1 − e^{−2Δt/τ})), as eskf_jacobians.discrete_Q."""
        c, L, q = self.cfg, self.layout, np.zeros(self.layout.ndx)
        q[L.dx["att"]] = c.gyro_noise ** 2 * dt_s
        q[L.dx["vel"]] = c.accel_noise ** 2 * dt_s
        q[L.dx["gyro_bias"]] = c.gyro_bias_rw ** 2 * dt_s
        q[L.dx["accel_bias"]] = c.accel_bias_rw ** 2 * dt_s
        if L.has("mag_bias"):
            q[L.dx["mag_bias"]] = c.mag_bias_rw ** 2 * dt_s
        if L.has("baro_bias"):
            q[L.dx["baro_bias"]] = c.baro_bias_rw ** 2 * dt_s
        if L.has("gnss_bias"):
            one_m = 1.0 - np.exp(-2.0 * dt_s / float(self.prm[PRM["gnss_bias_tau"]]))
            q[L.dx["gnss_bias"]] = np.array([c.gnss_bias_sigma ** 2] * 2 + [c.gnss_bias_sigma_d ** 2]) * one_m
        self.qd[:] = q
        self._qd_dt = dt_s

    def start(self, x0, P0) -> None:
        self.x[:] = x0
        self.P[:] = P0

    def predict(self, gyro_b_rps, accel_b_mps2, dt_s: float) -> bool:
        if self._qd_dt != dt_s:                   # rebuilt only when Δt changes
            self._discrete_q(dt_s)
        g, a = gyro_b_rps, accel_b_mps2
        T = self.dtype.type
        return K.ukfm_predict(self.x, self.P, self.layout.lay, self.prm, self.alpha, self.qd, T(g[0]), T(g[1]),
                              T(g[2]), T(a[0]), T(a[1]), T(a[2]), T(dt_s), self.L, self.Xs, self.Xi, self.xc)

    def fuse(self, kind: str, z, var) -> bool:
        if kind not in KINDS:
            raise ValueError(f"UKF-M has no model for {kind!r} (expected one of {', '.join(KINDS)})")
        m = MEAS_DIM[kind]
        self.z[:m] = z
        self.r[:m] = var
        return K.ukfm_update(self.x, self.P, self.layout.lay, self.prm, self.alpha, MEAS[kind], self.z[:m],
                             self.r[:m], self.L, self.Xs, self.Ys, self.Xi, self.yhat, self.S, self.Pxy, self.u,
                             self.dxi, self.xc, self.mw, self.Hw, self.yw,
                             self.Hc, self.hcols, self.Rw)
