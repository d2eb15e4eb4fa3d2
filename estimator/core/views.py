"""Read-only views of a navigation filter's published state, shared by ``Eskf`` and ``Inekf``.

The mixin needs ``xo`` (the current-time nominal state, storage order of ``layout``), ``P``,
``iv`` (the int vector of params.py), ``layout`` and the attempt ring ``_att``, ``_ah``
(core/attempts.py). Views are not writeable, so callers cannot
change filter state by accident; they follow the filter as it runs (no copies). With the filter's
``imu``/``push``/``initialise``/``warmup`` it makes up ``estimator.api.NavFilter``.
"""

from __future__ import annotations

import numpy as np

from estimator.core.attempts import drain_ring, ring_counters
from estimator.core.params import INT_NAMES, IV
from estimator.core.snapshot import fill_snapshot


class NavStateViews:
    """q_nb, v_ned_mps, p_ned_m, covariance, block(name) and counters() of a filter."""

    @staticmethod
    def _ro(a):
        v = a.view()
        v.flags.writeable = False
        return v

    @property
    def initialised(self) -> bool:
        return bool(self.iv[IV["initialised"]])

    @property
    def q_nb(self):
        return self._ro(self.xo[self.layout.x["att"]])

    @property
    def v_ned_mps(self):
        return self._ro(self.xo[self.layout.x["vel"]])

    @property
    def p_ned_m(self):
        return self._ro(self.xo[self.layout.x["pos"]])

    @property
    def covariance(self):
        return self._ro(self.P)

    def block(self, name: str):
        """Read-only view of a nominal block of the published state (e.g. ``gyro_bias``)."""
        return self._ro(self.xo[self.layout.x[name]])

    def counters(self) -> dict[str, int]:
        return {**{k: int(self.iv[IV[k]]) for k in INT_NAMES if k.startswith("n_")}, **ring_counters(self._ah)}

    def drain_attempts(self, out) -> int:
        """Move the fusion attempts recorded since the last call into ``out`` (``attempt_dtype`` of
        the filter's dtype, oldest first, as many as fit); returns how many (core/attempts.py)."""
        return drain_ring(self._att, self._ah, out)

    # ---------------------------------------------------------------- estimator.api.NavFilter
    estimates_position = True

    @property
    def has_mag_bias(self) -> bool:
        return self.layout.has("mag_bias")

    @property
    def has_gnss_bias(self) -> bool:
        return self.layout.has("gnss_bias")

    @property
    def gyro_bias_rps(self):
        """The current-time gyro-bias estimate (rad/s, read-only), zeros for a layout without one."""
        if not self.layout.has("gyro_bias"):
            return self._ro(np.zeros(3, self.dtype))
        return self._ro(self.xo[self.layout.x["gyro_bias"]])

    @property
    def t_horizon_us(self) -> int:
        """Sample time (µs) of the delayed-horizon state ``x``."""
        return int(self.iv[IV["t_horizon_us"]])

    def covariance_nav(self):
        """P in ESKF coordinates (body δθ, δv, δp, ...): the native P of a filter in those coordinates."""
        return self.covariance

    def snapshot_into(self, gyro_b_rps, out) -> None:
        """The published state into ``out`` (float64, laid out by ``snapshot.SNAP``; see ``fill_snapshot``)."""
        fill_snapshot(out, self.q_nb, self.v_ned_mps, self.p_ned_m, self.covariance_nav(), self.layout,
                      gyro_b_rps, self.gyro_bias_rps)
