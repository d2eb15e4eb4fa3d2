"""``MekfNav``: the attitude-only MEKF (mekf/filter.py) behind the navigation-filter interface.

The firmware feeds every filter the same navigation measurements (``estimator.api.NavFilter``:
3-D magnetometer, baro height, GNSS position and velocity, with their sample times). An AHRS uses
them differently, and this adapter is the one place that says how:

* **Alignment** from the accelerometer mean and one magnetometer sample alone (``estimates_position``
  is False: no GNSS fix is needed; p, v and the GNSS σ are ignored).
* **Magnetometer → magnetic heading**, never 3-D (a 3-D update would read the hard iron this filter
  cannot estimate as tilt too). The heading error of an uncalibrated hard iron is a bias of
  σ_ψ = √var / B_horizontal (≈ 5°) that changes only with heading, not white noise: fused at 50 Hz
  with R = σ_ψ², the heading would be trusted to 0.1° within a minute, and in a turn the
  heading-dependent hard-iron error would be read as gyro bias and then tilt. It is fused with the
  white-noise equivalent of a Gauss-Markov error of σ_ψ and correlation time τ =
  ``MEKF_HEADING_CORR_S``, R = 2 σ_ψ² τ / Δt (the same low-frequency density; Δt the interval since
  the previous sample, clamped to [1 ms, 1 s]), so it only bounds the heading in the long run; turns
  give the heading through the velocity-difference tilt reference.
* **GNSS velocity → tilt reference**: every fix goes to ``Mekf.set_velocity_ned`` with its sample
  time; the filter fuses the velocity change between fixes against the specific force integrated
  over the same interval, at the fixes' sample times (so turns, roll-in and the GNSS latency cost
  nothing), with ``MEKF_KIN_ACCEL_SIGMA`` of specific-force error beyond the fixes' own noise.
* **No position or velocity**: GNSS position and baro height are not used (``push`` returns −3,
  uncounted: they carry nothing an attitude filter can use); v, p and σ p are published NaN.

The wrapped filter is ``mekf`` (``Mekf`` with the accelerometer-bias block, 9 error states).
"""

from __future__ import annotations

import numpy as np

from estimator.core.snapshot import fill_snapshot
from estimator.eskf.filter import EskfConfig
from estimator.mekf.filter import Mekf, MekfConfig

MEKF_KIN_ACCEL_SIGMA = 0.05       # m/s², specific-force error of the velocity-difference tilt beyond the GNSS noise
MEKF_HEADING_CORR_S = 30.0        # s, correlation time of the hard-iron heading error (white-noise equivalent)

_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False


def mekf_config_from(cfg: EskfConfig) -> MekfConfig:
    """The AHRS tuning from the navigation filters' ``EskfConfig`` (same IMU figures, field, limits)."""
    return MekfConfig(gyro_noise=cfg.gyro_noise, gyro_bias_rw=cfg.gyro_bias_rw, mag_ned_gauss=cfg.mag_ned_gauss,
                      gravity_mps2=cfg.gravity_mps2, gyro_limit_rps=cfg.gyro_limit_rps,
                      accel_limit_mps2=cfg.accel_limit_mps2, max_imu_dt_us=cfg.max_imu_dt_us,
                      accel_bias=True, accel_bias_rw=cfg.accel_bias_rw, kin_accel_sigma_mps2=MEKF_KIN_ACCEL_SIGMA)


class MekfNav:
    """``estimator.api.NavFilter`` over an attitude-only ``Mekf`` (see the module docstring)."""

    name = "mekf"
    estimates_position = False
    has_mag_bias = False
    has_gnss_bias = False

    def __init__(self, config: EskfConfig | None = None, dtype=np.float64):
        c = config or EskfConfig()
        self.mekf = Mekf(mekf_config_from(c), dtype=dtype)
        m = self.mekf
        self.cfg, self.prm, self.status, self.layout, self.x = m.cfg, m.prm, m.status, m.layout, m.x
        self.dtype = m.dtype
        # horizontal field (gauss²) that turns a magnetometer variance into a heading variance
        self._b_h2 = c.mag_ned_gauss[0] ** 2 + c.mag_ned_gauss[1] ** 2
        self._t_mag_us = None
        self.imu = m.imu                      # bound once: the 1 kHz path pays no adapter frame
        self.warmup = m.warmup
        self.drain_attempts = m.drain_attempts

    # ---------------------------------------------------------------- inputs
    def initialise(self, t_us: int, accel_mean_b, mag_b, p_ned_m=None, v_ned_mps=None,
                   gnss_sigma=None, baro_from_gnss: bool = False, gyro_bias_rps=None) -> None:
        """Tilt from ``accel_mean_b``, heading from ``mag_b``, at IMU sample time ``t_us`` (p, v unused);
        ``gyro_bias_rps``: a prior for the gyro bias (rad/s, e.g. a stationary start's mean), or None."""
        self.mekf.initialise(t_us, accel_mean_b, mag_b, gyro_bias_rps=gyro_bias_rps)

    def push(self, kind: str, t_us: int, z, var) -> int:
        """``mag`` → magnetic heading (R: module docstring), ``gnss_vel`` → the tilt reference
        (``set_velocity_ned``, variance max(var)); ``gnss_pos`` / ``baro``: −3 (not used).
        Other kinds go to ``Mekf.push`` as they are."""
        if kind == "mag":
            dt = 0.02 if self._t_mag_us is None else min(max((t_us - self._t_mag_us) * 1e-6, 1e-3), 1.0)
            self._t_mag_us = t_us
            heading_var = var[0] / self._b_h2
            return self.mekf.push("heading", t_us, z, 2.0 * heading_var * MEKF_HEADING_CORR_S / dt)
        if kind == "gnss_vel":
            return self.mekf.set_velocity_ned(z, t_us, var)
        if kind in ("gnss_pos", "baro"):
            return -3
        return self.mekf.push(kind, t_us, z, var)

    # ---------------------------------------------------------------- published state
    def snapshot_into(self, gyro_b_rps, out) -> None:
        """q, σ roll/pitch/yaw and ω into ``out`` (SNAP layout); v, p and σ p NaN."""
        m = self.mekf
        fill_snapshot(out, m.q_nb, _NAN3, _NAN3, m.covariance, m.layout, gyro_b_rps, m.gyro_bias_rps)

    @property
    def initialised(self) -> bool:
        return self.mekf.initialised

    @property
    def t_horizon_us(self) -> int:
        """The MEKF's state is current-time (delayed fusions replay its attitude history): the newest IMU time."""
        return self.mekf.t_us

    @property
    def q_nb(self):
        return self.mekf.q_nb

    @property
    def v_ned_mps(self):
        return _NAN3

    @property
    def p_ned_m(self):
        return _NAN3

    @property
    def gyro_bias_rps(self):
        return self.mekf.gyro_bias_rps

    @property
    def covariance(self):
        return self.mekf.covariance

    def covariance_nav(self):
        """The MEKF's own P: its attitude error is the ESKF's (right, body frame)."""
        return self.mekf.covariance

    def block(self, name: str):
        return self.mekf.block(name)

    def counters(self) -> dict[str, int]:
        return self.mekf.counters()
