"""InEKF: right-invariant error on SE₂(3), X = Exp(ξ) X̂, left-multiplied update X⁺ = Exp(δ) X̂; delayed fusion.

``Inekf`` is the thin Python owner of the kernel buffers (the math is in inekf/kernels.py). Same
API shape as ``Eskf``: ``warmup()``, ``imu()``, ``push()``, ``initialise()``, read-only
``q_nb``/``v_ned_mps``/``p_ned_m``/``covariance``/``block(name)``, ``counters()``, ``status``.
It takes the ESKF's ``EskfConfig`` (same noise figures, gates, delays, initial sigmas).

State: X = (R_nb, v_ned, p_ned) ∈ SE₂(3) plus additive gyro and accel bias, hard iron (body),
baro bias and GNSS Gauss-Markov position bias (NED): the same 22 error states as the default
ESKF, with the same nominal storage (so ``block(name)`` means the same thing). The error state
differs: ξ = (φ, ρ_v, ρ_p) with φ in NED and ρ_v = δv + [v̂]× φ, ρ_p = δp + [p̂ − o]× φ (o: the
local origin, re-centred at the horizon position at every covariance step). ``covariance`` is
that native P; ``covariance_nav()`` maps it to the ESKF's coordinates (body δθ, δv, δp, biases)
for reports and NEES against code written for the ESKF.

Usage::

    f = Inekf(EskfConfig(), dtype=np.float64); f.warmup()
    f.imu(t_us, gyro_b_rps, accel_b_mps2)          # every IMU sample (float arrays), in time order
    f.push("gnss_pos", t_sample_us, z, var)         # any measurement, with its own sample time
    f.initialise(t_us, accel_mean, mag_b, p_ned, v_ned)   # once, from sensor data alone
"""

from __future__ import annotations

import numpy as np

from estimator.core.align import initial_covariance, initial_nominal
from estimator.core.layout import INEKF_PACK, Block, StateLayout
from estimator.core.params import IV, PRM
from estimator.core.status import MAX_MEAS_DIM, MEAS, MEAS_DIM, attempt_dtype, new_status
from estimator.core.views import NavStateViews
from estimator.eskf.filter import EskfConfig, apply_common_config, variance_limits
from estimator.inekf import kernels as K

SUPPORTED = ("gnss_pos", "gnss_vel", "baro", "mag")


# The InEKF's one layout definition: the nominal storage of the default ESKF's 22 error states;
# the att/vel/pos tangent blocks hold φ (NED), ρ_v, ρ_p. (Kahan compensation of v and p lives in
# the kernel's packed buffer, not in x.)
INEKF_BLOCKS = (
    Block("att", 4, 3, "rad"),
    Block("vel", 3, 3, "m/s"),
    Block("pos", 3, 3, "m"),
    Block("gyro_bias", 3, 3, "rad/s"),
    Block("accel_bias", 3, 3, "m/s^2"),
    Block("mag_bias", 3, 3, "gauss"),
    Block("baro_bias", 1, 1, "m"),
    Block("gnss_bias", 3, 3, "m"),
)


def inekf_layout(name: str = "inekf") -> StateLayout:
    """The InEKF layout (22 error states); see INEKF_BLOCKS."""
    if name != "inekf":
        raise ValueError(f"unknown InEKF layout {name!r}")
    return StateLayout("inekf", INEKF_BLOCKS)


def _skew(a) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _quat_to_rot_np(q) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class Inekf(NavStateViews):
    """Right-invariant EKF on SE₂(3) with additive biases (the default 22-state layout)."""

    name = "inekf"

    def __init__(self, config: EskfConfig | None = None, dtype=np.float64):
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, not {dtype}")
        K.ensure_cache_fresh()
        self.cfg = cfg = config or EskfConfig()
        if cfg.imu_buffer < 2 or cfg.meas_queue < 1 or cfg.cov_decim < 1:
            raise ValueError("imu_buffer ≥ 2, meas_queue ≥ 1 and cov_decim ≥ 1 are required")
        self.layout = L = inekf_layout()
        self.dtype = dtype
        n, nx, ni, nq = L.ndx, L.nx, cfg.imu_buffer, cfg.meas_queue
        # named views into the packed buffers (layout.INEKF_PACK; the kernels carve the same views)
        self._fb, self._ib, v = INEKF_PACK.allocate(dtype, K.buffer_shapes(nx, n, ni, nq, dtype))
        self.x, self.xo, self.xc, self.xoc, self.acc = v["x"], v["xo"], v["xc"], v["xoc"], v["acc"]
        self.origin = self.acc[K.ACC_ORG:K.ACC_ORG + 3]
        self.prm, self.var_min, self.var_max, self.P = v["prm"], v["var_min"], v["var_max"], v["P"]
        self.imu_d, self.mq_z, self.mq_r = v["imu_d"], v["mq_z"], v["mq_r"]
        self.lay, self.iv, self.imu_t, self.mq_t, self.mq_k = v["lay"], v["iv"], v["imu_t"], v["mq_t"], v["mq_k"]
        self.lay[:] = L.lay
        self.mq_k[:] = -1
        self.iv[IV["meas_queue_min_us"]] = np.iinfo(np.int64).max
        self.status = new_status(dtype)
        self._att, self._ah = v["attempts"].view(attempt_dtype(dtype)), v["attempt_head"]   # core/attempts.py
        self.x[L.x["att"].start] = 1.0
        self.xo[:] = self.x
        # the ESKF's per-block variance floors and ceilings (same block names and units)
        self.var_min[:], self.var_max[:] = variance_limits(L, dtype)
        self._z = np.zeros(MAX_MEAS_DIM, dtype)
        self._r = np.zeros(MAX_MEAS_DIM, dtype)
        self._step = K.inekf_step
        self._resume = K.inekf_resume
        self._apply_config()

    # ---------------------------------------------------------------- configuration
    def _apply_config(self) -> None:
        apply_common_config(self.cfg, self.prm, self.iv, SUPPORTED)

    def set_mag_reference(self, m_ned_gauss) -> None:
        self.prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] = m_ned_gauss

    # ---------------------------------------------------------------- compiled calls
    def imu(self, t_us: int, gyro_b_rps, accel_b_mps2) -> int:
        """One IMU sample (float arrays of 3, body FRD). ≥ 0: fusions done; −1: rejected and counted."""
        r = self._step(self._fb, self._ib, t_us, gyro_b_rps, accel_b_mps2)
        if r == -2:                      # K.FUSION_DUE: a measurement is due at the horizon
            return self._resume(self._fb, self._ib, self.status)
        return r

    def push(self, kind: str, t_us: int, z, var) -> int:
        """Queue measurement ``kind`` sampled at ``t_us`` with values z and variances var.

        Returns 0, or −1 (older than the horizon), −2 (queue full), −3 (kind not fused by the InEKF).
        """
        m = MEAS_DIM[kind]
        self._z[:m] = z
        self._r[:m] = var
        k = MEAS[kind] if kind in SUPPORTED else -1
        return K.inekf_push(self._fb, self._ib, k, t_us, self._z, self._r, m)

    # ---------------------------------------------------------------- initialisation
    def initialise(self, t_us: int, accel_mean_b, mag_b, p_ned_m, v_ned_mps,
                   gnss_sigma=(1.0, 1.0, 2.0), baro_from_gnss: bool = False, gyro_bias_rps=None) -> None:
        """Align from sensor data alone and start the filter at sample time ``t_us``.

        Tilt from the mean specific force, heading from the magnetometer against the world-model
        field, position and velocity from a GNSS fix whose total 1-σ is ``gnss_sigma`` (N, E, D).
        The initial covariance is built as in the ESKF in navigation coordinates (attitude error
        in NED: tilt about N and E, heading about D; δv, δp, biases, with the GNSS-bias and
        baro-bias correlations), then mapped to the invariant error, ρ_v = δv + [v̂]× φ and
        ρ_p = δp (the local origin starts at p̂).
        """
        c, L = self.cfg, self.layout
        m_ned = self.prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3].astype(np.float64)
        x = initial_nominal(L, accel_mean_b, mag_b, m_ned, p_ned_m, v_ned_mps)
        if gyro_bias_rps is not None:         # optional prior (a stationary start's mean gyro), as the ESKF
            x[L.x["gyro_bias"]] = gyro_bias_rps
        Pn = initial_covariance(L, c, gnss_sigma, baro_from_gnss)
        d = L.dx
        # navigation (φ in NED, δv, δp) → invariant (φ, ρ_v, ρ_p): ρ_v = δv + [v̂]× φ, ρ_p = δp
        Tm = np.eye(L.ndx)
        Tm[d["vel"], d["att"]] = _skew(np.asarray(v_ned_mps, float))
        P = Tm @ Pn @ Tm.T
        self.x[:] = x
        self.xo[:] = x
        self.P[:] = 0.5 * (P + P.T)
        self.origin[:] = x[L.x["pos"]]
        K.inekf_start(self._fb, self._ib, t_us)

    def warmup(self) -> None:
        """Compile every kernel for this dtype (float64 and own-dtype IMU inputs) on a scratch copy."""
        scratch = Inekf(self.cfg, self.dtype)
        g = np.array([0.0, 0.0, -9.80665])
        for inp in {np.dtype(np.float64), self.dtype}:
            w, a = np.zeros(3, inp), g.astype(inp)
            for k in range(30):
                scratch.imu(k * 1000, w, a)
        scratch.initialise(10_000, g, scratch.cfg.mag_ned_gauss, np.zeros(3), np.zeros(3))
        for kind in SUPPORTED:
            scratch.push(kind, 20_000, np.zeros(MEAS_DIM[kind]), np.ones(MEAS_DIM[kind]))
        for inp in {np.dtype(np.float64), self.dtype}:
            w, a = np.zeros(3, inp), g.astype(inp)
            for k in range(30, 400):
                scratch.imu(k * 1000, w, a)

    # ---------------------------------------------------------------- read-only views
    @property
    def covariance(self):
        """The native covariance of ξ = (φ, ρ_v, ρ_p, δb...) at the fusion horizon."""
        return self._ro(self.P)

    def covariance_nav(self) -> np.ndarray:
        """P in the ESKF's error coordinates (δθ body, δv, δp, biases), at the horizon (a copy).

        δθ_b = R̂ᵀ φ, δv = ρ_v − [v̂]× φ, δp = ρ_p − [p̂ − o]× φ (first order, X = Exp(ξ) X̂).
        """
        L, d = self.layout, self.layout.dx
        x = self.x.astype(np.float64)
        R = _quat_to_rot_np(x[L.x["att"]])
        Tm = np.eye(L.ndx)
        Tm[d["att"], d["att"]] = R.T
        Tm[d["vel"], d["att"]] = -_skew(x[L.x["vel"]])
        Tm[d["pos"], d["att"]] = -_skew(x[L.x["pos"]] - self.origin.astype(np.float64))
        P = np.asarray(self.P, np.float64)
        return Tm @ P @ Tm.T

