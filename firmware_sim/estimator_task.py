"""Estimator task: alignment, feeding the filter with time-stamped samples, and the published state.

Flow per 1 kHz tick: the IMU sample goes to ``filter.imu`` (the filter runs its delayed horizon
and output predictor inside); mag, baro and GNSS samples are queued with their sample times
whenever the drivers deliver them. Until aligned, samples are collected: tilt comes from the
mean accelerometer, heading from the latest magnetometer sample, position and velocity from the
first 3-D GNSS fix, and the filter starts at that fix's sample time. The baro height offset is
set at alignment so the baro agrees with the GNSS height (PX4 does the same). Every mag, baro and
GNSS sample first passes its ``data_validator.DataValidator``: a bit-identical repeat (a stuck
sensor) is not fused, and a sensor stuck for 0.5 s is flagged stale in ``health``.

The attitude-only MEKF aligns from the accelerometer and magnetometer alone. Its tilt reference
is the accelerometer against the GNSS velocity: every fix goes to ``set_velocity_ned`` with its
sample time, and the filter fuses the velocity change between fixes against the specific force
integrated over the same interval, at the fixes' sample times (so turns, roll-in and the 120 ms
GNSS latency cost nothing). It estimates the accelerometer bias (which would otherwise read as
1° of tilt per 17 mg). The magnetometer, whose uncalibrated hard iron this filter cannot
estimate, is fused as a magnetic heading only, as a weak long-term reference (see ``on_mag``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from estimator.core.params import IV
from estimator.core.snapshot import SNAP, empty_snapshot, euler_sigma_rad, nav_snapshot
from estimator.eskf.filter import Eskf, EskfConfig
from estimator.inekf.filter import Inekf
from estimator.mekf.filter import Mekf, MekfConfig
from estimator.ukfm.filter import UkfmFilter

from .data_validator import sensor_validators

FILTERS = {
    "eskf": "22-state ESKF: core 15 + magnetometer hard iron + baro bias + GNSS Gauss-Markov bias",
    "eskf15": "plain 15-state ESKF (attitude, velocity, position, gyro and accel bias)",
    "iekf": "the 22-state ESKF with the iterated update (Gauss-Newton on the single-step MAP, IKFoM form)",
    "inekf": "22-state right-invariant EKF on SE2(3) (R, v, p) + IMU biases, hard iron, baro and GNSS bias",
    "mekf": "9-state MEKF AHRS (attitude, gyro and accelerometer bias): GNSS-velocity tilt + magnetic heading",
    "ukfm": "UKF on the manifold over the ESKF's 22 states (sigma-point peer, delayed horizon; ~100x the ESKF's cost)",
}
ATTITUDE_ONLY = ("mekf",)
# MEKF tuning of the firmware (see on_mag, on_gnss)
MEKF_KIN_ACCEL_SIGMA = 0.05       # m/s², specific-force error of the velocity-difference tilt beyond the GNSS noise
MEKF_HEADING_CORR_S = 30.0        # s, correlation time of the hard-iron heading error (white-noise equivalent)


def make_filter(name: str, dtype, cfg: EskfConfig):
    if name in ("eskf", "eskf15"):
        return Eskf(cfg, layout=name, dtype=dtype)
    if name == "iekf":
        return Eskf(dataclasses.replace(cfg, iterated=True), layout="eskf", dtype=dtype)
    if name == "inekf":
        return Inekf(cfg, dtype=dtype)
    if name == "ukfm":
        return UkfmFilter(cfg, layout="eskf", dtype=dtype)
    if name == "mekf":
        mc = MekfConfig(gyro_noise=cfg.gyro_noise, gyro_bias_rw=cfg.gyro_bias_rw, mag_ned_gauss=cfg.mag_ned_gauss,
                        gravity_mps2=cfg.gravity_mps2, gyro_limit_rps=cfg.gyro_limit_rps,
                        accel_limit_mps2=cfg.accel_limit_mps2, max_imu_dt_us=cfg.max_imu_dt_us,
                        accel_bias=True, accel_bias_rw=cfg.accel_bias_rw, kin_accel_sigma_mps2=MEKF_KIN_ACCEL_SIGMA)
        return Mekf(mc, dtype=dtype)
    raise ValueError(f"unknown filter {name!r} (known: {', '.join(FILTERS)})")


class EstimatorTask:
    def __init__(self, filter_name: str, dtype, cfg: EskfConfig, gnss_gm_fraction: float = 0.8,
                 align_samples: int = 50, no_gnss_aid=None, static_gyro_bias=None):
        self.filter = make_filter(filter_name, dtype, cfg)
        # without GNSS (firmware_sim/no_gnss_aid.py): accel + mag alignment and a constant-position aid
        self.no_gnss_aid = no_gnss_aid
        self.static_gyro_bias = static_gyro_bias     # firmware_sim/static_align.py: gyro-bias prior, or None
        self.filter_name = filter_name
        self.attitude_only = filter_name in ATTITUDE_ONLY
        self._cfg = cfg
        self.set_mag_noise(cfg.mag_noise_gauss)
        self.set_baro_noise(cfg.baro_noise_m)
        self._t_mag_us = None
        self.gnss_white_fraction = (1.0 - gnss_gm_fraction) if self.filter.layout.has("gnss_bias") else 1.0
        self.align_samples = align_samples
        self._acc_sum = np.zeros(3)
        self._acc_n = 0
        self._mag_last = None
        self._baro_last_m = None
        self.baro_offset_m = None
        self.t_imu_us = -1
        self._gyro_last = np.zeros(3)
        self.n_imu_rejected = 0
        self.fusions = 0                      # running count of fusions attempted (any kind)
        self.input_log = None                 # firmware_sim.input_log.InputLog, for post-flight replay
        self.sensors = sensor_validators()    # stuck-value and timeout checks, before fusion (data_validator.py)
        self.numeric = {"checks": 0, "nonfinite_checks": 0, "min_eig_P": float("inf"), "max_q_norm_err": 0.0}
        self._filter_imu = self.filter.imu
        self._aligned = False
        # the published-state snapshot (estimator/core/snapshot.py), recomputed once per change of input
        self._ver = 0
        self._snap_ver = -1
        self._snap_arr = empty_snapshot()
        self._snap: list[float] = self._snap_arr.tolist()
        f = self.filter
        L = f.layout
        self._fast_snap = (isinstance(f, Eskf) and not self.attitude_only)
        if self._fast_snap:
            self._snap_ix = (L.x["att"].start, L.x["vel"].start, L.x["pos"].start,
                             L.x["gyro_bias"].start if L.has("gyro_bias") else -1,
                             L.dx["att"].start, L.dx["pos"].start)

    def warmup(self) -> None:
        self.filter.warmup()
        if self._fast_snap:       # compile the snapshot for this dtype outside the timed loop
            f = self.filter
            iq, iv, ip, ibg, da, dp = self._snap_ix
            nav_snapshot(np.zeros_like(f.xo), np.zeros_like(f.P), iq, iv, ip, ibg, da, dp, np.zeros(3),
                         empty_snapshot())

    def set_mag_noise(self, sigma_gauss: float) -> None:
        """Magnetometer noise, 1-σ per axis (gauss); also live, from the ground station (EKF_MAG_NOISE)."""
        cfg = self._cfg
        self.mag_noise_gauss = sigma_gauss
        # a filter without hard-iron states (the MEKF AHRS, the 15-state ESKF) must treat the
        # uncalibrated hard iron as noise: with R = σ_noise² alone its innovations are ~4× too large
        # (eskf15 on cruise: mean NIS 14.8 for dof 3) and the gate and the attitude fight over it
        self.mag_var = sigma_gauss ** 2 + (0.0 if self.filter.layout.has("mag_bias")
                                           else cfg.sigma0_mag_bias_gauss ** 2)
        # ... and as a heading error: σ_ψ = √mag_var / B_horizontal (rad)
        self.heading_var = self.mag_var / (cfg.mag_ned_gauss[0] ** 2 + cfg.mag_ned_gauss[1] ** 2)

    def set_baro_noise(self, sigma_m: float) -> None:
        """Baro height noise, 1-σ (m); also live, from the ground station (EKF_BARO_NOISE)."""
        self.baro_noise_m = sigma_m
        self.baro_var = sigma_m ** 2

    @property
    def aligned(self) -> bool:
        return self._aligned or self.filter.initialised

    # ---------------------------------------------------------------- inputs
    def on_imu(self, s) -> None:
        self._ver += 1
        r = self._filter_imu(s.t_us, s.gyro_b_rps, s.accel_b_mps2)
        if r < 0:
            self.n_imu_rejected += 1          # non-finite, out of range or out of order
            return
        self.fusions += r                     # fusions this sample caused (for latency probes)
        if self.input_log is not None:         # before alignment too: the horizon starts in the past
            self.input_log.on_imu(s.t_us, s.gyro_b_rps, s.accel_b_mps2)
        self.t_imu_us = s.t_us
        self._gyro_last = s.gyro_b_rps
        if self.no_gnss_aid is not None:
            self.no_gnss_aid.on_imu(self, s.t_us)
        if self._aligned:                     # nothing un-initialises a filter once it runs
            return
        f = self.filter
        if f.initialised:
            self._aligned = True
        else:
            self._acc_sum += s.accel_b_mps2
            self._acc_n += 1
            if self.static_gyro_bias is not None:
                self.static_gyro_bias.add(s.gyro_b_rps)
            if self.attitude_only and self._acc_n >= self.align_samples and self._mag_last is not None:
                f.initialise(s.t_us, self._acc_sum / self._acc_n, self._mag_last, **self.gyro_prior())

    @property
    def omega_b_rps(self) -> np.ndarray:
        """Newest body rate corrected by the estimated gyro bias (rad/s)."""
        if self.filter.initialised:
            return np.asarray(self._gyro_last, float) - self.filter.block("gyro_bias")
        return np.asarray(self._gyro_last, float)

    def on_mag(self, s) -> None:
        if not self.sensors["mag"].put(s.t_us, s.m_b_gauss):
            return                            # a bit-identical repeat: not a new measurement
        self._ver += 1
        if not self.filter.initialised:
            self._mag_last = np.array(s.m_b_gauss, dtype=float)
            return
        if self.attitude_only:
            # magnetic heading only (a 3-D update would read the hard iron as tilt too). Its error
            # is a bias of ~σ_ψ ≈ 5° that changes only with heading, not white noise: fused at 50 Hz
            # with R = σ_ψ², the heading would be trusted to 0.1° within a minute, and in a turn the
            # heading-dependent hard-iron error would be read as gyro bias and then tilt. It is fused
            # with the white-noise equivalent of a Gauss-Markov error of σ_ψ and correlation time τ,
            # R = 2 σ_ψ² τ / Δt (same low-frequency density), so it only bounds the heading in the long
            # run; turns give the heading through the velocity-difference tilt reference.
            dt = 0.02 if self._t_mag_us is None else min(max((s.t_us - self._t_mag_us) * 1e-6, 1e-3), 1.0)
            self._t_mag_us = s.t_us
            self.filter.push("heading", s.t_us, s.m_b_gauss, 2.0 * self.heading_var * MEKF_HEADING_CORR_S / dt)
            return
        var = self.mag_var
        self._push("mag", s.t_us, s.m_b_gauss, (var, var, var))

    def on_baro(self, t_us: int, h_amsl_m: float) -> None:
        if not self.sensors["baro"].put(t_us, h_amsl_m):
            return
        self._ver += 1
        if self.attitude_only:
            return
        if not self.filter.initialised:
            self._baro_last_m = h_amsl_m
            return
        if self.baro_offset_m is None:        # aligned without GNSS before any baro sample: no reference
            return
        self._push("baro", t_us, (h_amsl_m - self.baro_offset_m,), (self.baro_var,))

    def on_gnss(self, g) -> None:
        if not self.sensors["gnss"].put(g.t_us, g.p_ned_m, g.v_ned_mps):
            return
        if self.no_gnss_aid is not None:
            self.no_gnss_aid.on_gnss(g.t_us)
        self._ver += 1
        f = self.filter
        if self.attitude_only:
            if f.initialised:       # the tilt reference: velocity differences, fused at the fixes' sample times
                f.set_velocity_ned(g.v_ned_mps, g.t_us, g.s_acc_mps ** 2)
            return
        if not f.initialised:
            self._try_align(g)
            return
        wf = self.gnss_white_fraction
        self._push("gnss_pos", g.t_us, g.p_ned_m, (wf * g.h_acc_m ** 2, wf * g.h_acc_m ** 2, wf * g.v_acc_m ** 2))
        self._push("gnss_vel", g.t_us, g.v_ned_mps, (g.s_acc_mps ** 2,) * 3)

    def _push(self, kind: str, t_us: int, z, var) -> None:
        self.filter.push(kind, t_us, z, var)
        if self.input_log is not None:
            self.input_log.on_meas(kind, t_us, z, var)

    def gyro_prior(self) -> dict:
        """``initialise`` keywords: the stationary start's gyro bias when enabled and found, else none."""
        b = None if self.static_gyro_bias is None else self.static_gyro_bias.prior()
        return {} if b is None else {"gyro_bias_rps": b}

    def _try_align(self, g) -> None:
        if self._acc_n < self.align_samples or self._mag_last is None or self._baro_last_m is None:
            return
        if g.t_us > self.t_imu_us:
            return
        acc_mean = self._acc_sum / self._acc_n
        self.filter.initialise(g.t_us, acc_mean, self._mag_last, g.p_ned_m, g.v_ned_mps,
                               gnss_sigma=(g.h_acc_m, g.h_acc_m, g.v_acc_m), baro_from_gnss=True,
                               **self.gyro_prior())
        # baro height offset so that baro height = −p_d at alignment
        self.baro_offset_m = self._baro_last_m + float(g.p_ned_m[2])
        if self.input_log is not None and self.filter.initialised:
            self.input_log.on_start(int(self.filter.iv[IV["t_horizon_us"]]), self.filter.x, self.filter.covariance)

    # ---------------------------------------------------------------- numeric health (1 Hz)
    def housekeeping(self, t_us: int) -> None:
        """Track numeric health: the smallest eigenvalue of P, quaternion norm error, NaN."""
        f = self.filter
        if not f.initialised:
            return
        P = np.asarray(f.covariance, np.float64)
        q = np.asarray(f.q_nb, np.float64)
        finite = bool(np.all(np.isfinite(P)) and np.all(np.isfinite(q)))
        if not finite:
            self.numeric["nonfinite_checks"] += 1
            return
        self.numeric["min_eig_P"] = min(self.numeric["min_eig_P"], float(np.linalg.eigvalsh(P)[0]))
        self.numeric["max_q_norm_err"] = max(self.numeric["max_q_norm_err"], abs(float(np.linalg.norm(q)) - 1.0))
        self.numeric["checks"] += 1

    # ---------------------------------------------------------------- published state
    def snapshot(self) -> list[float]:
        """The published state as Python floats, laid out by ``estimator.core.snapshot.SNAP``.

        q, v, p (NaN where not estimated), σ of roll/pitch/yaw and of p, and the bias-corrected body
        rate. Computed once per change of the task's inputs (one compiled call for the ESKF), so
        the log, zenoh and every MAVLink stream of a tick share it. Before alignment: all NaN.
        """
        if self._snap_ver == self._ver:
            return self._snap
        f = self.filter
        out = self._snap_arr
        if not f.initialised:
            out[:] = np.nan
        elif self._fast_snap:
            iq, iv, ip, ibg, da, dp = self._snap_ix
            nav_snapshot(f.xo, f.P, iq, iv, ip, ibg, da, dp, self._gyro_last, out)
        else:
            q, v, p = self.published()
            out[SNAP["q"]], out[SNAP["v"]], out[SNAP["p"]] = q, v, p
            out[SNAP["sig_e"]] = self.euler_sigma_rad()
            out[SNAP["sig_p"]] = self.pos_sigma_m()
            out[SNAP["omega"]] = self.omega_b_rps
        self._snap = out.tolist()
        self._snap_ver = self._ver
        return self._snap

    def euler_sigma_rad(self) -> np.ndarray:
        """1-σ of roll, pitch, yaw of the published attitude (see ``euler_sigma_rad``)."""
        s = self.filter.layout.dx["att"]
        return euler_sigma_rad(self.filter.q_nb, self._cov_nav()[s, s])

    def published(self):
        """(q_nb, v_ned_mps, p_ned_m) of the current-time estimate; NaN where not estimated."""
        f = self.filter
        if self.attitude_only:
            nan3 = np.full(3, np.nan)
            return f.q_nb, nan3, nan3
        return f.q_nb, f.v_ned_mps, f.p_ned_m

    def pos_sigma_m(self) -> np.ndarray:
        if self.attitude_only:
            return np.full(3, np.nan)
        s = self.filter.layout.dx["pos"]
        return np.sqrt(np.maximum(np.diag(np.asarray(self._cov_nav()[s, s], float)), 0.0))

    def _cov_nav(self):
        """P in ESKF coordinates (body δθ, δv, δp, ...): the InEKF maps its invariant P."""
        f = self.filter
        return f.covariance_nav() if hasattr(f, "covariance_nav") else f.covariance
