"""The navigation-filter interface the firmware programs against: ``NavFilter`` (a ``typing.Protocol``).

Every filter the firmware can run satisfies it: ``eskf.filter.Eskf`` (``eskf``, ``eskf15``, ``iekf``),
``inekf.filter.Inekf``, ``ukfm.filter.UkfmFilter`` and ``mekf.nav.MekfNav`` (the attitude-only MEKF
behind an adapter that maps navigation measurements onto what an AHRS can use). The firmware's
estimator task uses nothing else: no ``hasattr`` probing, no state-layout offsets, no filter types.

Conventions (estimator/CONVENTIONS.md): time is int64 µs of the sample; NED / FRD; q_nb Hamilton
``[w, x, y, z]``; measurement kinds and their dimensions from ``core.status`` (``MEAS_KINDS``,
``MEAS_DIM``), values and per-axis variances in the kind's units.

Members
    ``name``                    the filter's short name (``"eskf"``, ``"inekf"``, ``"mekf"``, ``"ukfm"``)
    ``cfg``, ``prm``            its configuration object and live parameter vector (ground-station tunables)
    ``status``                  fusion status records, one per ``MEAS_KINDS`` entry (``core.status``), in place
    ``layout``                  the state layout (``core.layout.StateLayout``) of ``x`` and ``covariance``
    ``warmup()``                compile every kernel it uses for its dtype (no state touched)
    ``initialise(t_us, accel_mean_b, mag_b, p_ned_m, v_ned_mps, gnss_sigma, baro_from_gnss, gyro_bias_rps)``
                                align from sensor data and start at sample time ``t_us`` (a past fix's
                                time for a navigation filter); a filter that does not
                                ``estimates_position`` aligns from accel + mag alone at the newest IMU
                                sample's time (p, v and the GNSS σ unused)
    ``imu(t_us, gyro_b_rps, accel_b_mps2) -> int``
                                one IMU sample: ≥ 0 fusions it caused on the horizon, < 0 rejected (counted)
    ``push(kind, t_us, z, var) -> int``
                                queue a measurement with its sample time: 0 queued, < 0 not taken (late, full,
                                or a kind the filter has no use for)
    ``snapshot_into(gyro_b_rps, out)``
                                fill ``out`` (float64, ``core.snapshot.SNAP_LEN``) with the published state laid
                                out by ``core.snapshot.SNAP``; ``omega`` is ``gyro_b_rps`` (the newest accepted
                                gyro sample) minus the gyro-bias estimate. Needs ``initialised``.
    ``covariance_nav() -> ndarray``
                                the horizon covariance in ESKF coordinates (body δθ, δv, δp, biases ...; the
                                InEKF maps its invariant P); ``covariance`` is the native one (read-only)
    ``counters() -> dict``      the filter's integer counters (``n_*``; ``n_attempt_overflow`` and
                                ``n_attempt_unlogged``: attempts the attempt ring lost, 0 in a healthy run)
    ``drain_attempts(out) -> int``
                                move every fusion attempt (fused or rejected) recorded since the last call
                                into ``out`` (``core.status.attempt_dtype`` of the filter's dtype, oldest
                                first, as many as fit) and return how many (``core.attempts``: the ring the
                                compiled fusion path appends to; the innovation log drains it)
    ``initialised``             the filter runs (nothing un-initialises it)
    ``estimates_position``      it estimates velocity and position (else: attitude only; v, p published NaN,
                                alignment without a GNSS fix, baro and GNSS position not used)
    ``has_mag_bias``            it estimates the magnetometer hard iron (else the caller counts the
                                uncalibrated hard iron as magnetometer noise)
    ``has_gnss_bias``           it estimates the GNSS Gauss-Markov position error (else the fix's whole
                                variance is white noise to it)
    ``q_nb``, ``v_ned_mps``, ``p_ned_m``, ``gyro_bias_rps``
                                the current-time (output-predictor) estimate, NaN where not estimated
    ``x``, ``t_horizon_us``     the delayed-horizon nominal state and its time (NEES logs, replay start)
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class NavFilter(Protocol):
    """What the firmware's estimator task needs of a filter (see the module docstring)."""

    name: str
    cfg: object
    prm: np.ndarray
    status: np.ndarray
    layout: object
    x: np.ndarray

    def warmup(self) -> None: ...

    def initialise(self, t_us: int, accel_mean_b, mag_b, p_ned_m=None, v_ned_mps=None,
                   gnss_sigma=(1.0, 1.0, 2.0), baro_from_gnss: bool = False, gyro_bias_rps=None) -> None: ...

    def imu(self, t_us: int, gyro_b_rps, accel_b_mps2) -> int: ...

    def push(self, kind: str, t_us: int, z, var) -> int: ...

    def snapshot_into(self, gyro_b_rps, out: np.ndarray) -> None: ...

    def covariance_nav(self) -> np.ndarray: ...

    def counters(self) -> dict[str, int]: ...

    def drain_attempts(self, out: np.ndarray) -> int: ...

    @property
    def initialised(self) -> bool: ...

    @property
    def estimates_position(self) -> bool: ...

    @property
    def has_mag_bias(self) -> bool: ...

    @property
    def has_gnss_bias(self) -> bool: ...

    @property
    def q_nb(self) -> np.ndarray: ...

    @property
    def v_ned_mps(self) -> np.ndarray: ...

    @property
    def p_ned_m(self) -> np.ndarray: ...

    @property
    def gyro_bias_rps(self) -> np.ndarray: ...

    @property
    def covariance(self) -> np.ndarray: ...

    @property
    def t_horizon_us(self) -> int: ...
