"""ESKF: right (body-frame) attitude error, q = q̂ ⊗ Exp(δθ); delayed fusion at sample times.

``Eskf`` is the thin Python owner of the kernel arrays (see eskf/kernels.py for the math). It
validates shapes and dtypes once, calls the compiled kernels, and exposes read-only views of the
published current-time state. One instance runs in float32 or float64 from the same kernels.
Every kernel array (``x``, ``P``, ``prm``, the IMU ring, the queue, scratch ...) is a view of one
float buffer and one int64 buffer laid out by ``layout.ESKF_PACK``; the compiled entry points take
those two buffers, so a call from Python unboxes two arrays instead of nineteen.

Usage (what firmware_sim's estimator task does)::

    f = Eskf(EskfConfig(), layout="eskf", dtype=np.float64); f.warmup()
    f.imu(t_us, gyro_b_rps, accel_b_mps2)          # every IMU sample, in time order
    f.push("gnss_pos", t_sample_us, z, var)         # any measurement, with its own sample time
    f.initialise(t_us, accel_mean, mag_b, p_ned, v_ned)   # once, from sensor data alone
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import numpy as np

from estimator.core.align import initial_covariance, initial_nominal
from estimator.core.attempts import AH_LEN, ATTEMPT_RING_LEN, attempt_words
from estimator.core.kernel_common import status_words
from estimator.core.layout import ESKF_PACK, StateLayout, eskf_layout
from estimator.core.params import IV, N_INTS, N_PARAMS, PRM, new_ints
from estimator.core.snapshot import empty_snapshot, nav_snapshot
from estimator.core.status import MAX_MEAS_DIM, MEAS, MEAS_DIM, MEAS_KINDS, attempt_dtype, new_status, status_dtype
from estimator.core.views import NavStateViews
from estimator.eskf import kernels as K
from estimator.eskf.iterated_update import IEKF_MODES

DEG = np.pi / 180.0


@dataclass
class EskfConfig:
    """Tuning, in physical units. Defaults match the ``default`` sensor profile's figures."""

    gyro_noise: float = 0.0028 * DEG          # rad/s/√Hz
    accel_noise: float = 70e-6 * 9.80665      # m/s²/√Hz
    gyro_bias_rw: float = 1e-5                # rad/s²/√Hz
    accel_bias_rw: float = 1e-4               # m/s³/√Hz
    mag_bias_rw: float = 1e-5                 # gauss/s/√Hz
    baro_bias_rw: float = 0.02                # m/s/√Hz
    gnss_bias_sigma: float = np.sqrt(0.8) * 1.0   # m, GM part, horizontal
    gnss_bias_sigma_d: float = np.sqrt(0.8) * 2.0  # m, GM part, vertical
    gnss_bias_tau_s: float = 60.0
    gates_sigma: dict = field(default_factory=lambda: {"gnss_pos": 5.0, "gnss_vel": 5.0, "baro": 5.0, "mag": 5.0})
    lever_arm_b_m: tuple = (0.0, 0.0, 0.0)
    mag_ned_gauss: tuple = (0.215, 0.014, 0.433)
    gravity_mps2: float = 9.80665
    gap_accel_sigma_mps2: float = 3.0         # unknown manoeuvre while an IMU gap is bridged
    gap_rate_sigma_rps: float = 0.3
    gyro_limit_rps: float = 35.0              # ±2000 °/s
    accel_limit_mps2: float = 16 * 9.80665
    mag_noise_gauss: float = 0.005            # measurement noise 1-σ per axis
    baro_noise_m: float = 0.1
    delay_us: int = 150_000                   # fusion horizon behind the newest IMU sample
    cov_decim: int = 10                       # covariance prediction every 10 IMU samples (PX4: 10 ms)
    # second-order mean terms in the propagation (eskf/second_order.py): on by default, it keeps the
    # 30-seed ANEES inside its 95 % bounds with more margin (issue 4; figures in eskf/second_order.py)
    second_order: bool = True
    # iterated update of the nonlinear measurements (eskf/iterated_update.py; ``--filter iekf`` sets it):
    # at most iekf_max_iter steps (1 = the single-step ESKF), stop when max|δ| < iekf_tol,
    # step control "gn", "lm" (Nielsen) or "armijo". Armijo by default: plain Gauss-Newton
    # overshoots on the magnetometer right after alignment (8 seeds of cruise: yaw RMSE p90
    # 0.49° vs the ESKF's 0.35°, 82 % of epochs inside the ANEES bounds); Armijo keeps the ESKF's
    # figures (0.31°, 96-99 %)
    iterated: bool = False
    iekf_max_iter: int = 4
    iekf_tol: float = 1e-6
    iekf_mode: str = "armijo"
    iekf_lm_tau: float = 1e-3
    max_imu_dt_us: int = 50_000
    # aiding control (eskf/aid_control.py, as EKF2): after this long of GNSS gate rejections the position
    # and velocity are reset to the fix; after this long of magnetometer rejections its fusion falls
    # back (3-D → heading → none). ≤ 0 turns the control off.
    gnss_reset_timeout_s: float = 5.0
    mag_fault_timeout_s: float = 5.0
    imu_buffer: int = 512
    meas_queue: int = 64
    # initial 1-σ uncertainty
    sigma0_tilt_rad: float = 2.0 * DEG
    sigma0_yaw_rad: float = 10.0 * DEG
    sigma0_vel_mps: float = 0.5
    sigma0_gyro_bias_rps: float = 0.1 * DEG * 1.5
    sigma0_accel_bias_mps2: float = 0.02 * 9.80665 * 1.5
    sigma0_mag_bias_gauss: float = 0.02 * 1.5
    sigma0_baro_bias_m: float = 0.5


# Variance floors as 1-σ per block (float64, float32). float32 needs the larger ones: its Joseph
# update rounds at ~1e-7 of the prior variance, so a strongly observed state can otherwise reach
# zero or below (PX4 and ArduPilot both floor their variances for this reason).
FLOOR_SIGMA = {
    "att": (1e-7, 1e-5), "vel": (1e-6, 1e-4), "pos": (1e-5, 1e-3), "gyro_bias": (1e-9, 1e-7),
    "accel_bias": (1e-7, 1e-5), "mag_bias": (1e-7, 1e-5), "baro_bias": (1e-5, 1e-3), "gnss_bias": (1e-5, 1e-3),
}
CEIL_VAR = {"att": (np.pi / 2) ** 2}


def variance_limits(layout: StateLayout, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Per-index variance floors and ceilings for P's diagonal: two (ndx,) arrays in ``dtype``,
    floors FLOOR_SIGMA² (the float64 or float32 column), ceilings CEIL_VAR, else 1e6 (per-block
    units squared). Shared with the InEKF (same block names and units)."""
    col = 0 if np.dtype(dtype) == np.float64 else 1
    vmin = np.zeros(layout.ndx)
    vmax = np.full(layout.ndx, 1e6)
    for b in layout.blocks:
        if b.ndx:
            vmin[layout.dx[b.name]] = FLOOR_SIGMA[b.name][col] ** 2
            if b.name in CEIL_VAR:
                vmax[layout.dx[b.name]] = CEIL_VAR[b.name]
    return vmin.astype(dtype), vmax.astype(dtype)


# (prm / iv slot, EskfConfig field) pairs written by apply_common_config
_COMMON_PRM = (
    ("gyro_noise", "gyro_noise"), ("accel_noise", "accel_noise"), ("gyro_bias_rw", "gyro_bias_rw"),
    ("accel_bias_rw", "accel_bias_rw"), ("mag_bias_rw", "mag_bias_rw"), ("baro_bias_rw", "baro_bias_rw"),
    ("gnss_bias_sigma", "gnss_bias_sigma"), ("gnss_bias_sigma_d", "gnss_bias_sigma_d"),
    ("gnss_bias_tau", "gnss_bias_tau_s"), ("gravity", "gravity_mps2"),
    ("gap_accel_sigma", "gap_accel_sigma_mps2"), ("gap_rate_sigma", "gap_rate_sigma_rps"),
    ("gyro_limit", "gyro_limit_rps"), ("accel_limit", "accel_limit_mps2"),
)
_COMMON_IV = (("delay_us", "delay_us"), ("cov_decim", "cov_decim"), ("max_dt_us", "max_imu_dt_us"))


def apply_common_config(c: EskfConfig, p: np.ndarray, iv: np.ndarray, kinds) -> None:
    """Write the settings of ``c`` that the ESKF and the InEKF share: noise densities and random
    walks (continuous, per √Hz), the GNSS Gauss-Markov figures, the χ² gates of ``kinds``, lever
    arm (body, m), magnetic reference (NED, gauss), gravity, IMU-gap noise, IMU limits into the
    parameter vector ``p`` (N_PARAMS, slots ``PRM``), and delay, covariance decimation and the
    maximum IMU interval (µs) into the int vector ``iv`` (N_INTS, slots ``IV``)."""
    for slot, name in _COMMON_PRM:
        p[PRM[slot]] = getattr(c, name)
    for kind in kinds:
        p[PRM[f"gate_{kind}"]] = c.gates_sigma[kind]
    p[PRM["lever_x"]:PRM["lever_x"] + 3] = c.lever_arm_b_m
    p[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] = c.mag_ned_gauss
    for slot, name in _COMMON_IV:
        iv[IV[slot]] = getattr(c, name)


class Eskf(NavStateViews):
    """Error-state Kalman filter over a named layout (``eskf`` = 22 states, ``eskf15``)."""

    name = "eskf"

    def __init__(self, config: EskfConfig | None = None, layout: str | StateLayout = "eskf", dtype=np.float64):
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, not {dtype}")
        self.cfg = cfg = config or EskfConfig()
        self.layout = eskf_layout(layout) if isinstance(layout, str) else layout
        self.dtype = dtype
        L = self.layout
        n = L.ndx
        nq, ni = cfg.meas_queue, cfg.imu_buffer
        shapes = {"x": (L.nx,), "xo": (L.nx,), "prm": (N_PARAMS,), "acc": (K.ACC_LEN,), "var_min": (n,),
                  "var_max": (n,), "P": (n, n), "Pw": (n, n),
                  "imu_d": (ni, K.IMU_COLS), "mq_z": (nq, MAX_MEAS_DIM), "mq_r": (nq, MAX_MEAS_DIM),
                  "wk": K.work_shape(n, L.nx), "lay": L.lay.shape, "iv": (N_INTS,), "imu_t": (ni,),
                  "mq_t": (nq,), "mq_k": (nq,), "hcols": (2 * K.MAX_HCOLS,), "imu_f": (ni,),
                  "status": (status_words(len(MEAS_KINDS), dtype),),
                  "attempts": (attempt_words(ATTEMPT_RING_LEN, dtype),), "attempt_head": (AH_LEN,)}
        # every kernel array is a view of two buffers (layout.ESKF_PACK): one call from Python then
        # unboxes two arrays, not nineteen
        self._fb, self._ib, v = ESKF_PACK.allocate(dtype, shapes)
        self.x, self.xo, self.P, self.Pw, self.prm = v["x"], v["xo"], v["P"], v["Pw"], v["prm"]
        self.acc, self.imu_d, self.mq_z, self.mq_r, self.wk = v["acc"], v["imu_d"], v["mq_z"], v["mq_r"], v["wk"]
        self.var_min, self.var_max = v["var_min"], v["var_max"]
        self.lay, self.iv, self.imu_t, self.mq_t = v["lay"], v["iv"], v["imu_t"], v["mq_t"]
        self.mq_k, self.hcols, self.imu_f = v["mq_k"], v["hcols"], v["imu_f"]
        self.status = v["status"].view(status_dtype(dtype))
        self._att, self._ah = v["attempts"].view(attempt_dtype(dtype)), v["attempt_head"]   # core/attempts.py
        self.lay[:] = L.lay
        self.iv[:] = new_ints()
        self.x[L.x["att"].start] = 1.0
        self.xo[:] = self.x
        self.mq_k[:] = -1
        self.status[:] = new_status(dtype)
        self.var_min[:], self.var_max[:] = variance_limits(L, dtype)
        self._apply_config()
        # ``snapshot_into(gyro_b_rps, out)`` (estimator.api.NavFilter) is one compiled call with the
        # state arrays and block offsets bound here once: no Python frame, no lookups per call
        self.snapshot_into = partial(nav_snapshot, self.xo, self.P, *self._snapshot_offsets())

    def _snapshot_offsets(self) -> tuple[int, ...]:
        """(q, v, p, gyro bias (−1: none) in x; att, pos in dx): ``snapshot.nav_snapshot``'s offsets."""
        L = self.layout
        return (L.x["att"].start, L.x["vel"].start, L.x["pos"].start,
                L.x["gyro_bias"].start if L.has("gyro_bias") else -1, L.dx["att"].start, L.dx["pos"].start)

    # ---------------------------------------------------------------- configuration
    def _apply_config(self) -> None:
        c, p = self.cfg, self.prm
        apply_common_config(c, p, self.iv, ("gnss_pos", "gnss_vel", "baro", "mag"))
        p[PRM["second_order"]] = 1.0 if c.second_order else 0.0
        if c.iekf_mode not in IEKF_MODES:
            raise ValueError(f"iekf_mode must be one of {', '.join(IEKF_MODES)}, not {c.iekf_mode!r}")
        if not (int(c.iekf_max_iter) >= 1 and c.iekf_tol >= 0.0 and c.iekf_lm_tau > 0.0):
            raise ValueError("iekf_max_iter must be ≥ 1, iekf_tol ≥ 0 and iekf_lm_tau > 0")
        p[PRM["iterated"]] = 1.0 if c.iterated else 0.0
        self._iterated = 1 if c.iterated else None     # compiles the iterated update in (eskf.kernels)
        p[PRM["iekf_max_iter"]] = int(c.iekf_max_iter)
        p[PRM["iekf_tol"]] = c.iekf_tol
        p[PRM["iekf_mode"]] = IEKF_MODES[c.iekf_mode]
        p[PRM["iekf_lm_tau"]] = c.iekf_lm_tau
        self.iv[IV["gnss_reset_timeout_us"]] = max(int(round(c.gnss_reset_timeout_s * 1e6)), 0)
        self.iv[IV["mag_fault_timeout_us"]] = max(int(round(c.mag_fault_timeout_s * 1e6)), 0)

    def set_mag_reference(self, m_ned_gauss) -> None:
        self.prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3] = m_ned_gauss

    # ---------------------------------------------------------------- compiled calls
    def imu(self, t_us: int, gyro_b_rps, accel_b_mps2) -> int:
        """One IMU sample (sample time, gyro rad/s, accel m/s², body FRD). < 0: rejected."""
        if type(gyro_b_rps) is not np.ndarray or type(accel_b_mps2) is not np.ndarray:
            gyro_b_rps, accel_b_mps2 = np.asarray(gyro_b_rps, float), np.asarray(accel_b_mps2, float)
        return K.eskf_imu(self._fb, self._ib, t_us, gyro_b_rps, accel_b_mps2, self._iterated)

    def push(self, kind: str, t_us: int, z, var) -> int:
        """Queue measurement ``kind`` sampled at ``t_us`` with values z and variances var."""
        z, var, m = self._meas(kind, z, var)
        return K.eskf_push(self._fb, self._ib, MEAS[kind], t_us, z, var, m)

    def _meas(self, kind: str, z, var):
        """z and var as filter-dtype arrays of the kind's dimension (ValueError otherwise)."""
        m = MEAS_DIM[kind]
        dt = self.dtype
        if not (type(z) is np.ndarray and z.dtype == dt and z.shape == (m,)):
            z = np.asarray(z, dt).reshape(-1)
        if not (type(var) is np.ndarray and var.dtype == dt and var.shape == (m,)):
            var = np.asarray(var, dt).reshape(-1)
        if z.shape != (m,) or var.shape != (m,):
            raise ValueError(f"{kind}: expected {m} values and {m} variances, got {z.shape} and {var.shape}")
        return z, var, m

    # ---------------------------------------------------------------- initialisation
    def initialise(self, t_us: int, accel_mean_b, mag_b, p_ned_m, v_ned_mps,
                   gnss_sigma=(1.0, 1.0, 2.0), baro_from_gnss: bool = False, gyro_bias_rps=None) -> None:
        """Align from sensor data alone and start the filter at sample time ``t_us``.

        Tilt from the mean specific force, heading from the magnetometer against the world-model
        field, position and velocity from a GNSS fix whose total 1-σ is ``gnss_sigma`` (N, E, D).
        The initial covariance carries the correlations this creates: p̂ = z = p + b + w gives
        δp = −(b + w) and δb_gnss = b; with ``baro_from_gnss`` the baro offset was set from the
        same fix, so δb_baro = δp_d. ``gyro_bias_rps``: an optional prior of the gyro bias (the mean gyro of
        a stationary start); its σ stays ``sigma0_gyro_bias_rps``.
        """
        c, L = self.cfg, self.layout
        m_ned = self.prm[PRM["mag_n_x"]:PRM["mag_n_x"] + 3].astype(np.float64)
        x = self.x
        x[:] = initial_nominal(L, accel_mean_b, mag_b, m_ned, p_ned_m, v_ned_mps)
        if gyro_bias_rps is not None:
            x[L.x["gyro_bias"]] = gyro_bias_rps
        P = initial_covariance(L, c, gnss_sigma, baro_from_gnss)
        self.P[:] = P
        self.xo[:] = x
        K.eskf_start_packed(self._fb, self._ib, t_us)

    def warmup(self) -> None:
        """Compile every kernel for this dtype on a scratch copy (no state is touched)."""
        scratch = Eskf(self.cfg, self.layout, self.dtype)
        for k in range(30):
            scratch.imu(k * 1000, np.zeros(3), np.array([0.0, 0.0, -9.80665]))
        scratch.initialise(10_000, np.array([0.0, 0.0, -9.80665]), scratch.cfg.mag_ned_gauss,
                           np.zeros(3), np.zeros(3))
        for kind in MEAS_KINDS[:4]:
            scratch.push(kind, 20_000, np.zeros(MEAS_DIM[kind]), np.ones(MEAS_DIM[kind]))
        for k in range(30, 400):
            scratch.imu(k * 1000, np.zeros(3), np.array([0.0, 0.0, -9.80665]))
        scratch.snapshot_into(np.zeros(3), empty_snapshot())     # the published-state call, for this dtype

    # read-only views (q_nb, v_ned_mps, p_ned_m, covariance, block, counters) and the rest of
    # estimator.api.NavFilter (snapshot_into is bound in __init__): views.NavStateViews


def predict_direct(f: Eskf, gyro_b_rps, accel_b_mps2, dt_s: float) -> None:
    """One nominal + covariance predict on ``f.x, f.P`` without the delayed horizon (tests, bench)."""
    K.eskf_predict_packed(f._fb, f._ib, np.asarray(gyro_b_rps, float), np.asarray(accel_b_mps2, float), float(dt_s))


def fuse_direct(f: Eskf, kind: str, t_us: int, z, var) -> int:
    """Fuse one measurement into ``f.x, f.P`` at once (tests, bench). Returns the FUSE_* code."""
    z, var, _ = f._meas(kind, z, var)
    return K.eskf_fuse_packed(f._fb, f._ib, MEAS[kind], t_us, z, var, f._iterated)


def run_batch(f: Eskf, t_imu, imu, meas=()) -> int:
    """Replay IMU samples (t_imu (N,), imu (N, 6) = [gyro, accel]) and measurements in one call.

    ``meas`` holds tuples (arrival_index, kind, t_sample_us, z, var). Returns fusions attempted.
    """
    nm = len(meas)
    m_at = np.array([m[0] for m in meas], np.int64).reshape(nm)
    m_kind = np.array([MEAS[m[1]] for m in meas], np.int64).reshape(nm)
    m_t = np.array([m[2] for m in meas], np.int64).reshape(nm)
    m_dim = np.array([MEAS_DIM[m[1]] for m in meas], np.int64).reshape(nm)
    m_z = np.zeros((nm, MAX_MEAS_DIM), f.dtype)
    m_r = np.ones((nm, MAX_MEAS_DIM), f.dtype)
    for i, m in enumerate(meas):
        m_z[i, :m_dim[i]] = m[3]
        m_r[i, :m_dim[i]] = m[4]
    return K.eskf_run_batch_packed(f._fb, f._ib, np.asarray(t_imu, np.int64), np.asarray(imu, f.dtype), m_at,
                                   m_kind, m_t, m_z, m_r, m_dim, f._iterated)
