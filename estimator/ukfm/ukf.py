"""UKF-M: the unscented filter on the manifold, a sigma-point peer of the ESKF.

``Ukfm`` owns the arrays and calls the compiled kernels of ukfm/kernels.py (see there for the
math). Same tuning (``EskfConfig``), same layouts (``eskf15``, ``eskf``), same right body-frame
retraction and the ESKF's own measurement models, so the two compare state by state. Direct
use (no delayed horizon)::

    u = Ukfm(EskfConfig(), layout="eskf15"); u.start(x0, P0)
    u.predict(gyro_mean_b_rps, accel_mean_b_mps2, dt_s)     # every covariance interval (10 ms)
    u.fuse("gnss_pos", z, var)                               # gnss_pos, gnss_vel, baro, mag

The point set (``points``): ``"cubature"`` (``--filter ckf``: 2n points at ±√n, weights 1/(2n)) or
``"ut"`` (``--filter ukf``: the scaled unscented transform, 2n+1 points, ``alpha``, ``beta``,
``kappa``), both from estimator/reference/sigma_points.py (``cubature_points``, ``merwe_points``).

UT defaults α = 1, β = 2, κ = 0 (n = 21 or 22 here):

* α = 1, κ = 0 give λ = 0: the points sit at the cubature spread √n (what the filter is tuned and
  tested with) and Wm₀ = 0, so no mean weight is negative. A small α (Brossard et al.'s 10⁻³) gives
  Wm₀ = 1 − 1/α² ≈ −10⁶: ŷ = Wm₀ y₀ + Σ Wᵢ yᵢ then cancels ~6 digits, all of float32's, and the points
  at 10⁻³·√n σ differ from the centre below float32's resolution of a position of 10² m.
* β = 2 is the Gaussian-optimal kurtosis term (Julier); with α = 1 it gives Wc₀ = 2, the only
  difference from the cubature rule: + 2 ξ̄ ξ̄ᵀ in the prediction and + 2 (y₀ − ŷ)(·)ᵀ in S.
* κ = 0: κ = 3 − n (Julier's fourth-moment choice) would need n + κ > 0 / α² and makes Wm₀ < 0.

``form="auto"`` handles a negative Wc₀ (kernels.py): the prediction is taken about the propagated centre
(the central form, max(β − α², 0)), the update's S about ŷ unless Wc₀ < 0, then about y₀.
``form="plain"`` is the textbook form everywhere (k = β − α² in the prediction even when negative, S
always about ŷ with Wc₀): it exists to show what the auto form prevents (tests/test_ukf_ckf.py).
"""

from __future__ import annotations

import numpy as np

from estimator.core.params import PRM
from estimator.core.status import MEAS, MEAS_DIM
from estimator.eskf.filter import Eskf, EskfConfig
from estimator.reference.sigma_points import PointSet, cubature_points, merwe_points
from estimator.ukfm import kernels as K

KINDS = ("gnss_pos", "gnss_vel", "baro", "mag")
POINTS = ("cubature", "ut")
UT_DEFAULTS = {"alpha": 1.0, "beta": 2.0, "kappa": 0.0}


def point_set(n: int, points: str = "cubature", alpha: float = 1.0, beta: float = 2.0,
              kappa: float = 0.0) -> PointSet:
    """The reference point set of ``points`` for n error states (α, β, κ only for ``"ut"``)."""
    if points == "cubature":
        return cubature_points(n)
    if points == "ut":
        return merwe_points(n, alpha, beta, kappa)
    raise ValueError(f"unknown point set {points!r} (expected one of {', '.join(POINTS)})")


def point_params(ps: PointSet, form: str = "auto") -> np.ndarray:
    """The kernels' ``sp`` vector (kernels.SP_*) for ``ps``; ``form`` ``"auto"`` or ``"plain"``."""
    if form not in ("auto", "plain"):
        raise ValueError(f"unknown form {form!r} (expected auto or plain)")
    sp = np.zeros(K.SP_LEN)
    nl = 0.5 / float(ps.Wm[-1])                     # Wᵢ = 1 / (2(n + λ))
    sp[K.SP_NL] = nl
    if ps.central:
        sp[K.SP_WM0], sp[K.SP_WC0] = ps.Wm[0], ps.Wc[0]
    k = ps.beta - ps.alpha ** 2
    sp[K.SP_KUPD] = max(k, 0.0)
    if form == "auto":
        sp[K.SP_KPRED] = max(k, 0.0)
        sp[K.SP_CENTRAL] = 1.0 if ps.central and ps.Wc[0] < 0.0 else 0.0
    else:
        sp[K.SP_KPRED] = k if ps.central else 0.0
    return sp


class Ukfm:
    """UKF on the manifold over an ESKF layout, float64 or float32; ``points`` the point set (module doc)."""

    name = "ukfm"

    def __init__(self, config: EskfConfig | None = None, layout: str = "eskf15", dtype=np.float64,
                 points: str = "cubature", alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 form: str = "auto"):
        self.cfg = c = config or EskfConfig()
        ref = Eskf(c, layout, dtype)               # the ESKF's parameter array and layout: one source of truth
        self.layout = L = ref.layout
        self.prm = ref.prm.copy()
        self.dtype = dt = np.dtype(dtype)
        n, nx = L.ndx, L.nx
        self.points = point_set(n, points, alpha, beta, kappa)
        self.sp = point_params(self.points, form)
        self.xibar = np.zeros(n, dt)
        self.y0 = np.zeros(3, dt)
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
        return K.ukfm_predict(self.x, self.P, self.layout.lay, self.prm, self.sp, self.qd, T(g[0]), T(g[1]),
                              T(g[2]), T(a[0]), T(a[1]), T(a[2]), T(dt_s), self.L, self.Xs, self.Xi, self.xc,
                              self.xibar)

    def fuse(self, kind: str, z, var) -> bool:
        if kind not in KINDS:
            raise ValueError(f"UKF-M has no model for {kind!r} (expected one of {', '.join(KINDS)})")
        m = MEAS_DIM[kind]
        self.z[:m] = z
        self.r[:m] = var
        return K.ukfm_update(self.x, self.P, self.layout.lay, self.prm, self.sp, MEAS[kind], self.z[:m],
                             self.r[:m], self.L, self.Xs, self.Ys, self.Xi, self.yhat, self.S, self.Pxy, self.u,
                             self.dxi, self.xc, self.mw, self.Hw, self.yw,
                             self.Hc, self.hcols, self.Rw, self.y0)
