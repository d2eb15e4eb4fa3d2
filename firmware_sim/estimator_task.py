"""Estimator task: alignment, feeding the filter with time-stamped samples, and the published state.

Flow per 1 kHz tick: the IMU sample goes to ``filter.imu`` (the filter runs its delayed horizon
and output predictor inside); mag, baro and GNSS samples are queued with their sample times
whenever the drivers deliver them. Until aligned, samples are collected: tilt comes from the
mean accelerometer, heading from the latest magnetometer sample, position and velocity from the
first 3-D GNSS fix, and the filter starts at that fix's sample time. The baro height offset is
set at alignment so the baro agrees with the GNSS height (PX4 does the same). Every mag, baro and
GNSS sample first passes its ``data_validator.DataValidator``: a bit-identical repeat (a stuck
sensor) is not fused, and a sensor stuck for 0.5 s is flagged stale in ``health``.

Every fusion attempt the filter makes (fused or rejected) lands in its attempt ring
(estimator/core/attempts.py); the task drains the ring into the innovation log
(firmware_sim/innovation_log.py) in batches: before the attempts since the last drain can reach half
the ring (counted from an upper bound, the fusions ``imu`` reports plus one per queued measurement),
and at the end (``drain_attempts``). Every attempt comes from a queued measurement or an IMU sample's
fusions, so the ring holds at most half its size plus what arrives between two IMU samples (a few
measurements; 512 would be needed to lose a row, which is then counted, ``n_attempt_overflow``).

The task talks to its filter only through ``estimator.api.NavFilter``: it hands every filter the same
navigation measurements, and a filter that is not a navigation filter says so there. The
attitude-only MEKF (``estimates_position`` False) sits behind its adapter ``estimator.mekf.nav.MekfNav``,
which aligns from the accelerometer and magnetometer alone, fuses the magnetometer as a magnetic
heading and takes the GNSS velocity as its tilt reference (see there); the task aligns such a filter
at an IMU sample, without a fix, and then has no baro height offset (the baro is not fused).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from estimator.api import NavFilter
from estimator.core.attempts import ATTEMPT_RING_LEN
from estimator.core.snapshot import empty_snapshot
from estimator.eskf.filter import Eskf, EskfConfig
from estimator.inekf.filter import Inekf
from estimator.mekf.nav import MekfNav
from estimator.ukfm.filter import UkfmFilter
from estimator.ukfm.ukf import UT_DEFAULTS

from .data_validator import sensor_validators
from .innovation_log import InnovationLog

# a mag/baro/GNSS sample may be stamped after the newest IMU sample by the IMU link's latency (a few ms at
# most); one stamped 100 ms or more ahead of it carries a wrong timestamp
FUTURE_TOL_US = 100_000
CLIP_FRACTION = 0.995        # an IMU axis at ≥ 99.5 % of the filter's limit is clipped (see __init__)

FILTERS = {
    "eskf": "22-state ESKF: core 15 + magnetometer hard iron + baro bias + GNSS Gauss-Markov bias",
    "eskf15": "plain 15-state ESKF (attitude, velocity, position, gyro and accel bias)",
    "iekf": "the 22-state ESKF with the iterated update (Gauss-Newton on the single-step MAP, IKFoM form)",
    "inekf": "22-state right-invariant EKF on SE2(3) (R, v, p) + IMU biases, hard iron, baro and GNSS bias",
    "mekf": "9-state MEKF AHRS (attitude, gyro and accelerometer bias): GNSS-velocity tilt + magnetic heading",
    "ukf": "scaled-UT UKF on the manifold over the ESKF's 22 states (2n+1 points, alpha=1 beta=2 kappa=0; "
           "sigma-point peer, delayed horizon; ~100x the ESKF's cost)",
    "ckf": "cubature Kalman filter on the manifold over the ESKF's 22 states (2n points at +-sqrt(n); "
           "the UT with alpha=1 beta=0 kappa=0; ~100x the ESKF's cost)",
    "ukfm": "alias of ukf: Brossard et al.'s UKF-M is the 2n+1-point scaled UT (their alpha 1e-3 is replaced "
            "by 1 for float32; see estimator/ukfm/ukf.py)",
}
FILTER_ALIASES = {"ukfm": "ukf"}     # names that run another filter (``replay --filter all`` skips them)


def make_filter(name: str, dtype, cfg: EskfConfig) -> NavFilter:
    """The filter ``name`` (one of FILTERS) in ``dtype``, tuned by ``cfg``."""
    if name in ("eskf", "eskf15"):
        return Eskf(cfg, layout=name, dtype=dtype)
    if name == "iekf":
        return Eskf(dataclasses.replace(cfg, iterated=True), layout="eskf", dtype=dtype)
    if name == "inekf":
        return Inekf(cfg, dtype=dtype)
    if name in ("ukf", "ukfm"):
        return UkfmFilter(cfg, layout="eskf", dtype=dtype, points="ut", name=name, **UT_DEFAULTS)
    if name == "ckf":
        return UkfmFilter(cfg, layout="eskf", dtype=dtype, points="cubature", name=name)
    if name == "mekf":
        return MekfNav(cfg, dtype=dtype)
    raise ValueError(f"unknown filter {name!r} (known: {', '.join(FILTERS)})")


class EstimatorTask:
    """Alignment, the filter's inputs and the published state, over any ``estimator.api.NavFilter``."""

    def __init__(self, filter_name: str, dtype, cfg: EskfConfig, gnss_gm_fraction: float = 0.8,
                 align_samples: int = 50, no_gnss_aid=None, static_gyro_bias=None, innovation_log: bool = True):
        self.filter = f = make_filter(filter_name, dtype, cfg)
        # without GNSS (firmware_sim/no_gnss_aid.py): accel + mag alignment and a constant-position aid
        self.no_gnss_aid = no_gnss_aid
        self.static_gyro_bias = static_gyro_bias     # firmware_sim/static_align.py: gyro-bias prior, or None
        self.filter_name = filter_name
        self.attitude_only = not f.estimates_position
        self._cfg = cfg
        self.set_mag_noise(cfg.mag_noise_gauss)
        self.set_baro_noise(cfg.baro_noise_m)
        self.gnss_white_fraction = (1.0 - gnss_gm_fraction) if f.has_gnss_bias else 1.0
        self.align_samples = align_samples
        self._acc_sum = np.zeros(3)
        self._acc_n = 0
        self._mag_last = None
        self._baro_last_m = None
        self.baro_offset_m = None
        self.t_imu_us = -1
        self._gyro_last = np.zeros(3)
        self.n_imu_rejected = 0
        self.n_meas_future = {"mag": 0, "baro": 0, "gnss": 0}   # samples stamped ahead of the IMU clock
        # IMU samples with an axis at the full scale (clipped: PX4 counts these as accel/gyro clipping). The
        # firmware knows the full scale only as the filter's limits (samples beyond are rejected), which
        # round the chip's range up: 35 rad/s for ±2000 °/s (34.91 rad/s), 16 g for ±16 g; an axis within
        # CLIP_FRACTION of the limit is at full scale
        self.n_accel_clipped = 0
        self.n_gyro_clipped = 0
        self._accel_clip = cfg.accel_limit_mps2 * CLIP_FRACTION
        self._gyro_clip = cfg.gyro_limit_rps * CLIP_FRACTION
        self.fusions = 0                      # running count of fusions attempted (any kind)
        # the innovation log (None: off, the ring is not drained and counts its lost rows); drained
        # when the attempts since the last drain may reach half the ring (module docstring)
        self.innovations = InnovationLog(f.x.dtype, ATTEMPT_RING_LEN) if innovation_log else None
        self._drain_every = ATTEMPT_RING_LEN // 2
        self._drain_at = self._drain_every if innovation_log else float("inf")
        self.input_log = None                 # firmware_sim.input_log.InputLog, for post-flight replay
        self.sensors = sensor_validators()    # stuck-value and timeout checks, before fusion (data_validator.py)
        self._imu_check = self.sensors["imu"].put_key
        self.numeric = {"checks": 0, "nonfinite_checks": 0, "min_eig_P": float("inf"), "max_q_norm_err": 0.0}
        self._filter_imu = f.imu
        self._aligned = False
        # the published-state snapshot (estimator/core/snapshot.py), recomputed once per change of input
        self._ver = 0
        self._snap_ver = -1
        self._snap_arr = empty_snapshot()
        self._snap: list[float] = self._snap_arr.tolist()
        self._snapshot_into = f.snapshot_into

    def warmup(self) -> None:
        self.filter.warmup()          # every kernel, the snapshot's included, outside the timed loop

    def set_mag_noise(self, sigma_gauss: float) -> None:
        """Magnetometer noise, 1-σ per axis (gauss); also live, from the ground station (EKF_MAG_NOISE)."""
        self.mag_noise_gauss = sigma_gauss
        # a filter without hard-iron states (the MEKF AHRS, the 15-state ESKF) must treat the
        # uncalibrated hard iron as noise: with R = σ_noise² alone its innovations are ~4× too large
        # (eskf15 on cruise: mean NIS 14.8 for dof 3) and the gate and the attitude fight over it
        self.mag_var = sigma_gauss ** 2 + (0.0 if self.filter.has_mag_bias else self._cfg.sigma0_mag_bias_gauss ** 2)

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
        # stuck-IMU check (flag only: the sample propagates either way, see data_validator.sensor_validators)
        g, a = s.gyro_b_rps, s.accel_b_mps2
        if type(g) is not np.ndarray or type(a) is not np.ndarray:
            g, a = np.asarray(g, float), np.asarray(a, float)
        self._imu_check(s.t_us, g.tobytes() + a.tobytes())
        # clipping: an axis at the IMU's full scale (the filter's limit: beyond it a sample is rejected);
        # on Python floats: numpy reductions of a 3-vector cost ~20x more, at 1 kHz
        a0, a1, a2 = a.tolist()
        g0, g1, g2 = g.tolist()
        ca, cg = self._accel_clip, self._gyro_clip
        if abs(a0) >= ca or abs(a1) >= ca or abs(a2) >= ca:
            self.n_accel_clipped += 1
        if abs(g0) >= cg or abs(g1) >= cg or abs(g2) >= cg:
            self.n_gyro_clipped += 1
        if self.fusions >= self._drain_at:
            self.drain_attempts()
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
            # a filter without position aligns from accel + mag alone, at this sample; the others
            # at a GNSS fix (on_gnss)
            if self.attitude_only and self._acc_n >= self.align_samples and self._mag_last is not None:
                f.initialise(s.t_us, self._acc_sum / self._acc_n, self._mag_last, **self.gyro_prior())

    @property
    def omega_b_rps(self) -> np.ndarray:
        """Newest body rate corrected by the estimated gyro bias (rad/s)."""
        if self.filter.initialised:
            return np.asarray(self._gyro_last, float) - self.filter.gyro_bias_rps
        return np.asarray(self._gyro_last, float)

    def _from_future(self, kind: str, t_us: int) -> bool:
        """A sample stamped more than FUTURE_TOL_US after the newest IMU sample (the filter's clock) has a
        wrong timestamp (a forward jump): the filter would fuse it at a time it has not reached, as if it
        were measured then. Rejected and counted before any other check, so it leaves no trace."""
        if self.t_imu_us >= 0 and t_us > self.t_imu_us + FUTURE_TOL_US:
            self.n_meas_future[kind] += 1
            return True
        return False

    def on_mag(self, s) -> None:
        if self._from_future("mag", s.t_us):
            return
        if not self.sensors["mag"].put(s.t_us, s.m_b_gauss):
            return                            # a bit-identical repeat: not a new measurement
        self._ver += 1
        if not self.filter.initialised:
            self._mag_last = np.array(s.m_b_gauss, dtype=float)
            return
        var = self.mag_var
        self._push("mag", s.t_us, s.m_b_gauss, (var, var, var))

    def on_baro(self, t_us: int, h_amsl_m: float) -> None:
        if self._from_future("baro", t_us):
            return
        if not self.sensors["baro"].put(t_us, h_amsl_m):
            return
        self._ver += 1
        if not self.filter.initialised or self.baro_offset_m is None:
            # not aligned yet, or aligned without a GNSS fix (attitude only): no height offset, no fusion
            self._baro_last_m = h_amsl_m
            return
        var = self.baro_var
        self._push("baro", t_us, (h_amsl_m - self.baro_offset_m,), (var,))

    def on_gnss(self, g) -> None:
        if self._from_future("gnss", g.t_us):
            return
        if not self.sensors["gnss"].put(g.t_us, g.p_ned_m, g.v_ned_mps):
            return
        if self.no_gnss_aid is not None:
            self.no_gnss_aid.on_gnss(g.t_us)
        self._ver += 1
        if not self.filter.initialised:
            self._try_align(g)
            return
        wf = self.gnss_white_fraction
        self._push("gnss_pos", g.t_us, g.p_ned_m, (wf * g.h_acc_m ** 2, wf * g.h_acc_m ** 2, wf * g.v_acc_m ** 2))
        self._push("gnss_vel", g.t_us, g.v_ned_mps, (g.s_acc_mps ** 2,) * 3)

    def _push(self, kind: str, t_us: int, z, var) -> None:
        self.filter.push(kind, t_us, z, var)
        self._drain_at -= 1                   # a push may fuse at once (the MEKF's velocity fix): one attempt
        if self.input_log is not None:
            self.input_log.on_meas(kind, t_us, z, var)

    def gyro_prior(self) -> dict:
        """``initialise`` keywords: the stationary start's gyro bias when enabled and found, else none."""
        b = None if self.static_gyro_bias is None else self.static_gyro_bias.prior()
        return {} if b is None else {"gyro_bias_rps": b}

    def _try_align(self, g) -> None:
        if self.attitude_only:                # aligns in on_imu, without a fix
            return
        if self._acc_n < self.align_samples or self._mag_last is None or self._baro_last_m is None:
            return
        if g.t_us > self.t_imu_us:
            return
        f = self.filter
        acc_mean = self._acc_sum / self._acc_n
        f.initialise(g.t_us, acc_mean, self._mag_last, g.p_ned_m, g.v_ned_mps,
                     gnss_sigma=(g.h_acc_m, g.h_acc_m, g.v_acc_m), baro_from_gnss=True, **self.gyro_prior())
        # baro height offset so that baro height = −p_d at alignment
        self.baro_offset_m = self._baro_last_m + float(g.p_ned_m[2])
        if self.input_log is not None and f.initialised:
            self.input_log.on_start(f.t_horizon_us, f.x, f.covariance)

    def drain_attempts(self) -> int:
        """Move the filter's recorded fusion attempts into the innovation log (also at the end of a
        run); returns how many. Nothing when the log is off."""
        log = self.innovations
        if log is None:
            return 0
        total = 0
        while (n := self.filter.drain_attempts(log.buffer)) > 0:
            log.take(n)
            total += n
        self._drain_at = self.fusions + self._drain_every
        return total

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
        rate (``NavFilter.snapshot_into``: one compiled call for the ESKF). Computed once per change of
        the task's inputs, so the log, zenoh and every MAVLink stream of a tick share it. Before
        alignment: all NaN.
        """
        if self._snap_ver == self._ver:
            return self._snap
        out = self._snap_arr
        if not self._aligned and not self.filter.initialised:      # _aligned: no property call per tick
            out[:] = np.nan
        else:
            self._snapshot_into(self._gyro_last, out)
        self._snap = out.tolist()
        self._snap_ver = self._ver
        return self._snap
